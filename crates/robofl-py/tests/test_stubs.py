"""The type stubs (robofl/_core.pyi) describe the extension module as it is: every name,
signature and class that exists at run time, and nothing else (mypy's stubtest)."""

import subprocess
import sys


def test_the_stubs_match_the_extension_module():
    done = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "robofl"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
