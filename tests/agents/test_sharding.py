"""Stage III over several devices (``agents.sharding``): two forced host devices give the
one-device run's parameters and losses for the same seed and global batch."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxbroncho.agents import sharding


@pytest.mark.timeout(600)
def test_two_devices_follow_one_device():
    """In a fresh process (the device count is fixed when JAX starts): PPO on the
    corridor, 3 updates on one device and with the env batch split over two. The
    environments must step identically, the parameters (which the updates move by
    ~1e-2) agree to float32 reassociation, the env states sit half on each device
    and the parameters on both."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    script = Path(__file__).with_name("sharding_check.py")
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                         text=True, timeout=540, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["devices"] == 2 and r["updates"] == 3
    assert r["env_shards"] == [[4], [4]]
    assert r["env_spec"] in ("P('batch',)", "PartitionSpec('batch',)")
    assert r["param_replicated"] and r["env_equal"]
    assert r["moved"] > 1e-3  # the updates did change the parameters
    assert r["param_diff"] < 1e-5 * max(1.0, r["param_scale"]), r
    assert r["metric_diff"] < 1e-4, r


def test_a_batch_that_does_not_split_is_refused():
    sharding.check_batch(64, 512, 2)
    with pytest.raises(ValueError, match="num_envs = 63 does not split over 2 devices"):
        sharding.check_batch(63, 504, 2)
    with pytest.raises(ValueError, match="minibatch .* = 9 does not split over 2"):
        sharding.check_batch(64, 9, 2)
    with pytest.raises(ValueError, match="devices = 0"):
        sharding.check_batch(64, 512, 0)
