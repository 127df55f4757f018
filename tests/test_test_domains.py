"""The test harness's ROS domains: a domain held by one test process is never handed to another."""
from __future__ import annotations

import subprocess
import sys

from conftest import REPO, _locked_domain


def test_a_held_domain_is_skipped_by_the_next_taker_and_free_again_once_released():
    held, lock = _locked_domain()
    # another process on the machine walking from the same place: it must pass over the held domain
    code = ("import sys; sys.path.insert(0, 'tests'); import conftest; "
            f"conftest._next_domain = lambda: {held}; print(conftest._locked_domain()[0])")
    other = int(subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                               check=True).stdout)
    assert other != held
    lock.close()
    again = int(subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                               check=True).stdout)
    assert again == held
