"""Importing refu protects two-thread runs from OpenMP's spinning wait: it sets OMP_WAIT_POLICY=PASSIVE
before torch loads libgomp, keeps a policy the user chose, and cannot (so does not pretend to) change it
once torch is loaded."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def policy_after(code: str, **env: str) -> str:
    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    base["PYTHONPATH"] = str(ROOT) + os.pathsep + base.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code + "; import os; print(os.environ.get('OMP_WAIT_POLICY'))"],
                         env=base | env, capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_importing_refu_first_makes_openmp_wait_passively():
    assert policy_after("import refu") == "PASSIVE"
    assert policy_after("import refu.pipeline") == "PASSIVE"


def test_a_policy_the_user_set_is_kept():
    assert policy_after("import refu", OMP_WAIT_POLICY="ACTIVE") == "ACTIVE"


def test_after_torch_is_loaded_refu_leaves_the_environment_alone():
    pytest.importorskip("torch")
    assert policy_after("import torch, refu") == "None"
