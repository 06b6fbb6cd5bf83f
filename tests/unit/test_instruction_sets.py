"""The learning-sensitive tests once more with torch's CPU kernels forced to another
instruction set: a test whose expectation holds only on the processor that wrote it fails
here, on this machine, before it fails on another one (docs/testing.md)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# The tests whose outcome follows what torch, BLAS or sklearn compute: the learner, its
# updates and targets, HER and MHER batches, the normalizers, the density model, the
# replay methods, and the one training loop. Those that train for minutes (-m slow) stay
# out: their bounds are checked once, natively.
LEARNING_SENSITIVE = ["test_learning_guard.py", "test_agent.py", "test_her.py", "test_mher.py",
                      "test_normalizer.py", "test_density.py", "test_priorities.py",
                      "test_replay.py", "test_sampler_contract.py", "test_trainer.py"]


def capability_of(env: dict) -> str:
    done = subprocess.run([sys.executable, "-c", "import torch; "
                           "print(torch.backends.cpu.get_cpu_capability())"],
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("capability", ["avx2", "default"])
def test_the_learning_sensitive_tests_pass_on_another_instruction_set(capability, tmp_path):
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability}
    # torch names what it took; a processor without AVX2 cannot be forced up to it.
    taken = capability_of(env)
    if taken.lower() != capability:
        pytest.skip(f"torch on this processor runs {taken} kernels when asked for {capability}")
    files = [os.path.join(ROOT, "tests", "unit", name) for name in LEARNING_SENSITIVE]
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "not slow", "-p", "no:cacheprovider",
         "-p", "no:xdist", "--basetemp", str(tmp_path / "pytest"), *files],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=850)
    tail = "\n".join((done.stdout + done.stderr).splitlines()[-40:])
    assert done.returncode == 0, f"with ATEN_CPU_CAPABILITY={capability}:\n{tail}"
