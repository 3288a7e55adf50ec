"""The bench's command line refuses bad arguments before it builds or compiles anything."""

import pytest

from jaxbroncho import bench


@pytest.mark.parametrize("argv, message", [
    (["physics", "--batch", "0"], "--batch: 0 must be >= 1"),
    (["physics", "--steps", "-2"], "--steps: -2 must be >= 1"),
    (["physics", "--n-endo", "two"], "--n-endo: 'two' is not an integer"),
    (["render", "--n-sheath", "10"], "--n-sheath only applies to 'physics', not 'render'"),
    (["env", "--stages"], "--stages only applies to 'physics', not 'env'"),
    (["render", "--warmup", "3"], "--warmup only applies to 'physics', not 'render'"),
    (["env", "--n-sheath", "8", "--n-endo", "4"], "--n-sheath, --n-endo only apply to"),
    (["physics", "--autoreset"], "--autoreset only applies to 'env', not 'physics'"),
    (["env", "--rollout", "16"], "--rollout only applies to 'env --autoreset'"),
    (["env", "--autoreset", "--rollout", "0"], "--rollout: 0 must be >= 1"),
    (["train", "--stages"], "--stages only applies to 'physics', not 'train'"),
    (["tensile"], "invalid choice: 'tensile'"),
])
def test_bad_arguments_are_refused_with_their_name(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        bench.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
