"""Run pytest and exit with its status, skipping interpreter teardown.

Blender-as-a-module can crash while Python shuts down after all tests passed (seen with the
bpy 4.2 wheel after add-on re-registration; Blender issues #131922 / #148959), which would turn a
green run red. pytest's own result is the truth, so we flush and leave with it directly.
Usage: python tools/run_tests.py [pytest args...]
"""
import os
import sys

if __name__ == "__main__":  # spawned multiprocessing workers re-import this file: never rerun pytest there
    import pytest

    rc = int(pytest.main(sys.argv[1:]))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
