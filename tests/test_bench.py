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


def _report(what="render", /, **changes):  # positional-only: ``what=`` is a change
    out = {"what": what, "batch": 4, "seconds": 0.5, "per_s": 8.0, "compile_s": 3.0,
           "devices": ["cpu:0"], "extra": "kept"}
    if what == "physics":
        out.update(peer="mujoco", peer_per_s=2.0, ratio=4.0)
    out.update(changes)
    return {k: v for k, v in out.items() if v is not None}


@pytest.mark.parametrize("what, changes, message", [
    ("render", dict(per_s=None), "no 'per_s' field"),
    ("env", dict(seconds=0.0), "'seconds' = 0.0 is not a finite number > 0"),
    ("train", dict(per_s=float("nan")), "'per_s' = nan"),
    ("env", dict(compile_s=-1.0), "'compile_s' = -1.0 is not a finite number >= 0"),
    ("render", dict(batch=True), "'batch' = True is not of type int"),
    ("render", dict(devices="cpu"), "'devices' = 'cpu' is not of type list"),
    ("render", dict(what="env"), "'what', 'batch' or 'devices' wrong"),
    ("physics", dict(peer_per_s=None), "no 'peer_per_s' field"),
    ("physics", dict(ratio=3.0), "ratio 3.0 != per_s / peer_per_s"),
])
def test_a_report_that_breaks_the_contract_is_refused(what, changes, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        bench.check_report(what, _report(what, **changes))


@pytest.mark.parametrize("what", sorted(bench.COMMANDS))
def test_json_prints_the_report_alone_as_its_last_line(what, monkeypatch, capsys):
    """The printing and checking of main, with each layer's bench replaced by a fixed
    report (running the real ones needs the default anatomy: minutes of baking and
    compiling each; ``check_report`` runs on their real reports in every bench call)."""
    import json

    monkeypatch.setitem(bench.COMMANDS, what, lambda args: _report(what))
    bench.main([what, "--batch", "4", "--json"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and json.loads(lines[0]) == _report(what)
    bench.main([what, "--batch", "4"])  # a table of the fields, then the same JSON
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[-1]) == _report(what)
    assert [line.split()[0] for line in lines[:-1]] == list(_report(what))
    bad = _report(what, per_s=None)
    monkeypatch.setitem(bench.COMMANDS, what, lambda args: bad)
    with pytest.raises(ValueError, match="no 'per_s' field"):
        bench.main([what, "--json"])
    assert capsys.readouterr().out == ""  # nothing printed for a broken report
