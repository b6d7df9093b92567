"""tools/build_extension.py picks wheels by platform *and* Python tag, from a cache keyed by both.

The bug this guards: ``cache/wheels/<platform>/`` used to be shared by every Python and the filter ignored
the Python tag, so once a cp313 onnxruntime wheel was cached, a cp311 build bundled it (and the reverse).
The filter follows the rule Blender's installer applies (``_extensions_wheel_filter_for_this_system`` in
``bl_pkg/bl_extension_ops.py``, identical in 4.2.23, 5.0.1 and 5.2.3): exact ``cpXY``/``py3`` tag, or a
stable-ABI wheel built for that Python or an older one. The download tests use pip and PyPI (the files
come from pip's cache after the first run); no bpy needed.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import build_extension  # noqa: E402

ORT = build_extension.runtime_pins()["onnxruntime"]
ORT311 = f"onnxruntime-{ORT}-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"
ORT313 = f"onnxruntime-{ORT}-cp313-cp313-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"


@pytest.mark.parametrize("filename, platform, python, fits", [
    (ORT311, "linux-x64", "3.11", True),
    (ORT311, "linux-x64", "3.13", False),
    (ORT313, "linux-x64", "3.13", True),
    (ORT313, "linux-x64", "3.11", False),
    (ORT313, "windows-x64", "3.13", False),
    ("tokenizers-0.23.3-cp310-abi3-win_arm64.whl", "windows-arm64", "3.11", True),    # stable ABI, older
    ("tokenizers-0.23.3-cp310-abi3-win_arm64.whl", "windows-arm64", "3.13", True),
    ("tokenizers-0.23.3-cp314-abi3-win_arm64.whl", "windows-arm64", "3.13", False),   # stable ABI, newer
    ("tokenizers-0.23.3-cp310-cp310-win_arm64.whl", "windows-arm64", "3.11", False),  # not stable ABI
    ("onnxruntime-1.19.2-cp311-cp311-macosx_11_0_universal2.whl", "macos-arm64", "3.11", True),
    ("onnxruntime-1.19.2-cp311-cp311-macosx_11_0_universal2.whl", "macos-x64", "3.11", True),
    ("packaging-26.4-py3-none-any.whl", "windows-x64", "3.13", True),
    ("six-1.17.0-py2.py3-none-any.whl", "linux-x64", "3.11", True),
])
def test_wheel_filter_checks_platform_and_python_tag(filename, platform, python, fits):
    assert build_extension.wheel_fits(filename, platform, python) is fits


def test_python_tag_and_a_clear_error_for_others():
    assert build_extension.python_tag("3.11") == "cp311" and build_extension.python_tag("3.13") == "cp313"
    with pytest.raises(build_extension.BuildError, match="unsupported Python version"):
        build_extension.python_tag("3")


def _pick(cache: Path, python: str, *, offline: bool = False) -> list[str]:
    return sorted(p.name for p in build_extension.download_wheels("linux-x64", cache, python=python,
                                                                  offline=offline))


def _ort_tag(names: list[str]) -> str:
    (ort,) = [n for n in names if n.startswith("onnxruntime-")]
    return ort.split("-")[2]


@pytest.mark.parametrize("order", [("3.13", "3.11"), ("3.11", "3.13")])
def test_each_python_gets_its_own_wheels_in_either_order(tmp_path, order):
    cache = tmp_path / "wheels"
    picks = {python: _pick(cache, python) for python in order}
    for python in order:
        tag = build_extension.python_tag(python)
        assert _ort_tag(picks[python]) == tag, picks
        assert sorted(p.name for p in (cache / "linux-x64" / tag).glob("onnxruntime-*")) == [
            n for n in picks[python] if n.startswith("onnxruntime-")]
        # Offline (cache only) gives the same pick, whichever Python filled the cache last.
        assert _pick(cache, python, offline=True) == picks[python]
    assert len({n for names in picks.values() for n in names if n.startswith("tokenizers-")}) == 1   # abi3


def test_a_wrong_python_wheel_in_the_cache_is_never_picked(tmp_path):
    """The reported case: a cp313 onnxruntime in the 3.11 cache folder (as the old shared layout left it)
    must not be bundled for 3.11; offline, the build fails naming what is missing instead."""
    cache = tmp_path / "wheels"
    (cache / "linux-x64" / "cp311").mkdir(parents=True)
    for name in _pick(cache, "3.13"):
        shutil.copy2(cache / "linux-x64" / "cp313" / name, cache / "linux-x64" / "cp311" / name)
    with pytest.raises(build_extension.BuildError, match="Python 3.11"):
        _pick(cache, "3.11", offline=True)
    assert _ort_tag(_pick(cache, "3.11")) == "cp311"   # online: pip fetches the right one; the filter picks it


def test_every_platform_has_a_filter_rule_and_the_defaults_build():
    assert set(build_extension._PLATFORM_RULES) == set(build_extension.PLATFORM_TAGS)
    assert set(build_extension.DEFAULT_PLATFORMS) == set(build_extension.PLATFORM_TAGS) - {"macos-x64"}
