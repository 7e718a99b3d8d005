"""The launcher's OpenMP default: set only where the user chose no OpenMP waiting of their own, and set before torch
loads libgomp (libgomp reports the spin count it read when OMP_DISPLAY_ENV=VERBOSE)."""

import os
import re
import subprocess
import sys

from trainer.perf import OPENMP_DEFAULTS, openmp_defaults


def test_openmp_defaults_fill_only_an_environment_without_the_users_choice():
    env: dict[str, str] = {"PATH": "/bin"}
    assert openmp_defaults(env) == {"OMP_WAIT_POLICY": "PASSIVE"} == OPENMP_DEFAULTS
    assert env == {"PATH": "/bin", "OMP_WAIT_POLICY": "PASSIVE"}
    for users in ({"OMP_WAIT_POLICY": "ACTIVE"}, {"GOMP_SPINCOUNT": "1000"}, {"OMP_WAIT_POLICY": ""}):
        env = dict(users)
        assert openmp_defaults(env) == {}
        assert env == users  # untouched


# (the command, the user's environment, the spin count libgomp must report): libgomp's own default is 300000 spins,
# PASSIVE is 0, ACTIVE 30000000000
CASES = {
    "launcher, nothing set": (["-m", "prefstudy", "train", "--help"], {}, "0"),
    "launcher, user's OMP_WAIT_POLICY": (
        ["-m", "prefstudy", "train", "--help"],
        {"OMP_WAIT_POLICY": "ACTIVE"},
        "30000000000",
    ),
    "launcher, user's GOMP_SPINCOUNT": (["-m", "prefstudy", "train", "--help"], {"GOMP_SPINCOUNT": "1000"}, "1000"),
    "torch without the launcher": (["-c", "import torch"], {}, "300000"),
}


def test_the_launcher_sets_openmp_waiting_before_torch_loads_and_the_users_setting_wins():
    procs = {}
    for name, (args, users, _) in CASES.items():
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
        env.update(users, OMP_DISPLAY_ENV="VERBOSE")
        procs[name] = subprocess.Popen(
            [sys.executable, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    for name, p in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, (name, err)
        found = re.findall(r"GOMP_SPINCOUNT = '(\d+)'", err)
        assert found == [CASES[name][2]], (name, found)
        if CASES[name][0][0] == "-m":
            assert out.startswith("usage: prefstudy train")
