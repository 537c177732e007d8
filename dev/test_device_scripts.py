"""The GPU host's scripts (dev/device_*.sh) run only on that host: check here, on any machine, that they parse and
that device_call.sh refuses an unknown plan before it installs anything. ``python -m pytest dev``"""

import subprocess
from pathlib import Path

import pytest

SCRIPTS = sorted(Path(__file__).resolve().parent.glob("*.sh"))


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_script_parses(script):
    r = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_device_call_refuses_an_unknown_plan_before_installing(tmp_path):
    script = next(p for p in SCRIPTS if p.name == "device_call.sh")
    r = subprocess.run(["bash", str(script), "fine-tune"], capture_output=True, text=True, cwd=tmp_path,
                       env={"OUT": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 2 and "unknown plan 'fine-tune'" in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert not (tmp_path / "install.log").exists()  # nothing installed
