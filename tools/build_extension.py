"""Assemble the MotionReFit Blender extension zip without a Blender binary.

Usage::

    .venv/bin/python tools/build_extension.py [--platforms linux-x64 windows-x64 ...] [--out dist/]
                                              [--split-platforms] [--python-versions 3.11 3.13]
                                              [--wheel-cache DIR] [--offline] [--validate-with PYTHON ...]

One zip serves Blender 4.2 LTS through 5.2 LTS: it carries the runtime wheels for both Pythons Blender
embeds (3.11 for 4.2-5.0, 3.13 for 5.1+), and Blender's installer unpacks only the wheels whose Python tag
and platform match the running Blender (``bl_pkg.bl_extension_ops._extensions_wheel_filter_for_this_system``,
the same code in 4.2.23, 5.0.1 and 5.2.3).

Steps:

1. Stage the zip root in ``cache/extension-build/motionrefit/``: the ``motionrefit_addon/`` package (its
   ``__init__.py`` becomes the zip's ``__init__.py``; the shipped ``weights/`` come with it), the repository's
   ``blender_manifest.toml`` with generated ``platforms`` and ``wheels`` lists, and ``wheels/``.
2. Wheels: ``onnxruntime`` and ``tokenizers`` (versions pinned in ``requirements/runtime.txt``) for every
   requested platform and Python, fetched with ``pip download --no-deps --only-binary=:all: --python-version
   3.X --platform ...`` into the ignored ``cache/wheels/<platform>/cp3X/`` (reused on later runs; keyed by
   Python tag so a cp313 wheel is never picked for a 3.11 build, and each pick is checked against both
   tags). Nothing else is bundled: an inference session needs neither of onnxruntime's declared
   dependencies ``protobuf``, ``packaging``, ``flatbuffers`` (used only by its model-conversion, quantisation
   and transformer tools), nor tokenizers' ``huggingface-hub`` (downloads from the Hub, which the extension
   never does); the install test runs an edit with them made unimportable. In Blender 4.2-5.0 all
   extensions share one wheel folder where the newest version of a package wins, so a bundled ``protobuf``
   could replace another extension's. Never bundled either: ``numpy`` (Blender's own; a bundled copy would
   shadow it for every add-on) and ``usd-core`` (would shadow Blender's own ``pxr``).
3. Run Blender's own packager, ``bl_pkg/cli/blender_ext.py build`` from the installed ``bpy`` wheel, with
   Blender's tag list, which validates the manifest and writes ``dist/motionrefit-<version>.zip`` (or one zip
   per platform with ``--split-platforms``: ``motionrefit-<version>-<platform>.zip``). Each zip is then
   validated again by the packager of every ``--validate-with`` interpreter (e.g. the Blender 4.2 and 5.2
   test environments), so one build is checked by the oldest and the newest supported Blender.

Exit status 0 on success; errors name what failed and how to fix it.
"""
from __future__ import annotations

import argparse
import importlib.util
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ADDON_DIR = REPO / "motionrefit_addon"
MANIFEST = REPO / "blender_manifest.toml"
#: The Pythons Blender embeds: 3.11 in 4.2 LTS - 5.0, 3.13 in 5.1 and 5.2 LTS.
PYTHON_VERSIONS = ("3.11", "3.13")

#: Blender platform -> pip ``--platform`` tags to accept, most specific first.
PLATFORM_TAGS: dict[str, tuple[str, ...]] = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "windows-x64": ("win_amd64",),
    "windows-arm64": ("win_arm64",),
    "macos-arm64": ("macosx_14_0_arm64", "macosx_11_0_arm64", "macosx_10_12_universal2",
                    "macosx_10_9_universal2"),
    # onnxruntime 1.32 publishes no macOS x86-64 wheel (Intel Macs): building for it fails with a clear message.
    "macos-x64": ("macosx_14_0_x86_64", "macosx_11_0_x86_64", "macosx_10_12_universal2",
                  "macosx_10_9_universal2"),
}
#: Every platform onnxruntime 1.32 publishes wheels for (both Pythons).
DEFAULT_PLATFORMS = ("linux-x64", "windows-x64", "windows-arm64", "macos-arm64")
#: The runtime packages bundled as wheels; versions come from requirements/runtime.txt.
RUNTIME_PACKAGES = ("onnxruntime", "tokenizers")
#: Declared dependencies that are deliberately left out (see the module docstring), and anything that would
#: shadow Blender's own copy. A wheel of one of these in the pick is an error.
NOT_NEEDED = ("protobuf", "packaging", "flatbuffers", "huggingface-hub")
NEVER_BUNDLE = ("numpy", "usd-core", "bpy", *NOT_NEEDED)
#: Files inside motionrefit_addon/ that never go into the zip.
STAGE_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", ".*", "*.tmp", "*.blend1")


class BuildError(RuntimeError):
    """The extension could not be built; the message says why and what to do."""


def runtime_pins(requirements: Path = REPO / "requirements" / "runtime.txt") -> dict[str, str]:
    """``{package: version}`` for :data:`RUNTIME_PACKAGES` from the pinned runtime requirements."""
    pins: dict[str, str] = {}
    for line in requirements.read_text().splitlines():
        m = re.match(r"^\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s#;]+)", line)
        if m:
            pins[m.group(1).lower()] = m.group(2)
    missing = [p for p in RUNTIME_PACKAGES if p not in pins]
    if missing:
        raise BuildError(f"{requirements} pins no version for {', '.join(missing)}; add 'NAME==VERSION' lines")
    return {p: pins[p] for p in RUNTIME_PACKAGES}


def wheel_requirements() -> list[str]:
    return [f"{name}=={ver}" for name, ver in runtime_pins().items()]


def _wheel_name(filename: str) -> str:
    return filename.split("-")[0].lower().replace("_", "-")


def python_tag(python: str) -> str:
    """``"3.11"`` -> ``"cp311"``."""
    m = re.fullmatch(r"3\.(\d+)", python)
    if not m:
        raise BuildError(f"unsupported Python version {python!r}; give 3.X, e.g. {' or '.join(PYTHON_VERSIONS)}")
    return f"cp3{m.group(1)}"


def download_wheels(platform: str, cache: Path, *, python: str = PYTHON_VERSIONS[0],
                    offline: bool = False) -> list[Path]:
    """Wheels for one Blender ``platform`` (e.g. ``linux-x64``) and one Blender ``python`` (``"3.11"``),
    downloaded into ``cache/<platform>/<python tag>/``; every picked wheel fits both."""
    if platform not in PLATFORM_TAGS:
        raise BuildError(f"unknown platform {platform!r}; choose from {', '.join(PLATFORM_TAGS)}")
    dest = cache / platform / python_tag(python)
    dest.mkdir(parents=True, exist_ok=True)
    reqs = wheel_requirements()
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
           "--python-version", python, "--implementation", "cp", "--dest", str(dest)]
    for tag in PLATFORM_TAGS[platform]:
        cmd += ["--platform", tag]
    if offline:
        cmd += ["--no-index", "--find-links", str(dest)]
    cmd += reqs
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        hint = (" (onnxruntime publishes no macOS x86-64 wheel for this version: Intel Macs are not supported)"
                if platform == "macos-x64" else "")
        raise BuildError(f"pip could not fetch the Python {python} wheels for {platform}{hint}:\n"
                         f"{proc.stderr.strip()[-2000:]}\n"
                         "Check network access to PyPI, or run once online so the cache is filled.")
    wanted = {_wheel_name(r.split("==")[0]): r.split("==")[1] for r in reqs}
    picked: list[Path] = []
    for name, version in wanted.items():
        hits = sorted(p for p in dest.glob("*.whl")
                      if _wheel_name(p.name) == name and p.name.split("-")[1] == version
                      and wheel_fits(p.name, platform, python))
        if not hits:
            raise BuildError(f"no {name}=={version} wheel for {platform} and Python {python} in {dest}")
        picked.append(hits[-1])
    for p in picked:
        if _wheel_name(p.name) in NEVER_BUNDLE:
            raise BuildError(f"refusing to bundle {p.name}: it would shadow Blender's own copy or another "
                             "extension's, and the add-on does not need it")
    return picked


#: Blender platform -> (wheel platform tag prefix, accepted suffixes): the architecture rule Blender's
#: installer applies (it ignores the glibc and macOS versions in the tag).
_PLATFORM_RULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "linux-x64": ("manylinux", ("_x86_64",)),
    "windows-x64": ("win_amd64", ("",)),
    "windows-arm64": ("win_arm64", ("",)),
    "macos-arm64": ("macosx_", ("_arm64", "_universal2")),
    "macos-x64": ("macosx_", ("_x86_64", "_universal2")),
}


def _fits_platform(filename: str, platform: str) -> bool:
    prefix, suffixes = _PLATFORM_RULES[platform]
    return any(t == "any" or (t.startswith(prefix) and t.endswith(suffixes))
               for t in filename[:-4].split("-")[-1].split("."))


def _fits_python(filename: str, python: str) -> bool:
    """Whether the wheel runs on CPython ``python`` ("3.11"), by the rule Blender's installer applies:
    the exact ``cp3X`` / ``py3`` tag, or a stable-ABI (``abi3``) wheel built for that Python or an older one."""
    py_tags, abi_tag = filename[:-4].split("-")[-3:-1]
    want = tuple(int(x) for x in python.split("."))
    for tag in py_tags.split("."):
        m = re.fullmatch(r"(?:cp|py)(\d)(\d*)", tag)
        if not m:
            continue
        major, minor = int(m.group(1)), int(m.group(2)) if m.group(2) else None
        if minor is None:                      # py3: any 3.x
            if major == want[0]:
                return True
        elif (major, minor) == want:
            return True
        elif abi_tag == "abi3" and major == want[0] and (major, minor) <= want:
            return True
    return False


def wheel_fits(filename: str, platform: str, python: str) -> bool:
    """Whether Blender on ``platform`` with Python ``python`` would install this wheel."""
    return _fits_platform(filename, platform) and _fits_python(filename, python)


def manifest_with_wheels(text: str, platforms: list[str], wheels: list[str]) -> str:
    """The manifest ``text`` with ``platforms`` and ``wheels`` keys inserted before its first table."""
    data = tomllib.loads(text)
    for key in ("platforms", "wheels"):
        if key in data:
            raise BuildError(f"{MANIFEST.name} must not set {key!r}: the build generates it")
    lines = text.splitlines()
    first_table = next((i for i, ln in enumerate(lines) if re.match(r"^\s*\[", ln)), len(lines))
    block = ["# Generated by tools/build_extension.py", "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]",
             "wheels = ["] + [f'  "./wheels/{w}",' for w in wheels] + ["]", ""]
    out = "\n".join(lines[:first_table] + block + lines[first_table:]) + "\n"
    tomllib.loads(out)  # still valid TOML
    return out


_FIND_BPY = ("import importlib.util, sys; s = importlib.util.find_spec('bpy'); "
             "print(list(s.submodule_search_locations)[0] if s and s.submodule_search_locations else '')")


def blender_ext_script(python: str | None = None) -> tuple[Path, Path]:
    """``(blender_ext.py, tags.py)`` from the ``bpy`` wheel installed for ``python`` (default: this
    interpreter), located without importing bpy."""
    if python is None:
        spec = importlib.util.find_spec("bpy")
        root = (Path(list(spec.submodule_search_locations)[0])
                if spec is not None and spec.submodule_search_locations else None)
        where = "this Python"
    else:
        proc = subprocess.run([python, "-c", _FIND_BPY], capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"could not run {python}: {proc.stderr.strip()[-500:]}")
        root = Path(proc.stdout.strip()) if proc.stdout.strip() else None
        where = python
    if root is None:
        raise BuildError(f"the 'bpy' module is not installed in {where}; run the build with .venv/bin/python "
                         "(pip install bpy==5.0.1), whose wheel contains Blender's extension packager")
    for version_dir in sorted(root.glob("[0-9]*.[0-9]*"), reverse=True):
        script = version_dir / "scripts" / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
        tags = version_dir / "scripts" / "modules" / "_bpy_internal" / "extensions" / "tags.py"
        if script.is_file():
            return script, tags
    raise BuildError(f"no bl_pkg/cli/blender_ext.py under {root}; reinstall the bpy wheel")


def stage(stage_dir: Path, platforms: list[str], wheels: list[Path]) -> Path:
    """Lay out the zip root in ``stage_dir`` (emptied first)."""
    if not (ADDON_DIR / "__init__.py").is_file():
        raise BuildError(f"{ADDON_DIR}/__init__.py is missing: the add-on package is the zip root")
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    shutil.copytree(ADDON_DIR, stage_dir, ignore=STAGE_IGNORE)
    (stage_dir / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, stage_dir / "wheels" / w.name)
    manifest = manifest_with_wheels(MANIFEST.read_text(), platforms, [w.name for w in wheels])
    (stage_dir / "blender_manifest.toml").write_text(manifest)
    return stage_dir


def check_weights(stage_dir: Path) -> str:
    """Verify the staged ``weights/`` (every file's sha256 against ``manifest.json``) so a damaged model
    is never packaged; returns a one-line summary (a warning when no weights are shipped yet)."""
    folder = stage_dir / "weights"
    if not (folder / "manifest.json").is_file():
        return ("warning: no weights/manifest.json: the extension runs only with a Model Folder set in its "
                "preferences until the exporter ships the weights")
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from motionrefit_addon.core.weights import WeightsError, load_manifest
    try:
        manifest = load_manifest(folder)
    except WeightsError as exc:
        raise BuildError(f"the weights to be packaged are not valid: {exc}") from exc
    roles = ", ".join(sorted(manifest.files))
    return f"weights: model_version {manifest.model_version!r} ({roles}), hashes verified"


def run_blender_ext(args: list[str], python: str | None = None) -> str:
    """Run Blender's packager (``blender_ext.py``) of ``python``'s bpy wheel (default: this one's) with
    Blender's tag list; returns its output. The script needs only the standard library."""
    script, tags = blender_ext_script(python)
    cmd = [python or sys.executable, str(script), *args]
    if args and args[0] in ("build", "validate") and tags.is_file():
        cmd.insert(3, f"--valid-tags={tags}")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise BuildError(f"Blender {script.parts[-6]}'s packager failed ({' '.join(args[:1])}):\n{out}")
    return out


def build(platforms: list[str], out_dir: Path, *, split_platforms: bool = False,
          pythons: tuple[str, ...] | list[str] = PYTHON_VERSIONS,
          wheel_cache: Path = REPO / "cache" / "wheels", offline: bool = False,
          stage_dir: Path = REPO / "cache" / "extension-build" / "motionrefit",
          validate_with: list[str] = ()) -> list[Path]:
    """Build the extension; returns the written zip path(s)."""
    if not platforms:
        raise BuildError("give at least one platform")
    if not pythons:
        raise BuildError("give at least one Python version")
    wheels: dict[str, Path] = {}
    for platform in platforms:
        for python in pythons:
            for w in download_wheels(platform, wheel_cache, python=python, offline=offline):
                wheels.setdefault(w.name, w)   # an abi3 wheel (tokenizers) serves both Pythons
    stage(stage_dir, platforms, sorted(wheels.values(), key=lambda p: p.name))
    print(check_weights(stage_dir))
    run_blender_ext(["validate", str(stage_dir)])
    out_dir.mkdir(parents=True, exist_ok=True)
    version = tomllib.loads(MANIFEST.read_text())["version"]
    before = set(out_dir.glob("motionrefit-*.zip"))
    args = ["build", "--source-dir", str(stage_dir), "--output-dir", str(out_dir)]
    if split_platforms:
        args.append("--split-platforms")
    print(run_blender_ext(args))
    if split_platforms:
        zips = [out_dir / f"motionrefit-{version}-{p.replace('-', '_')}.zip" for p in platforms]
    else:
        zips = [out_dir / f"motionrefit-{version}.zip"]
    missing = [z for z in zips if not z.is_file()]
    if missing:
        raise BuildError(f"the packager reported success but wrote no {missing[0].name} "
                         f"(found {sorted(p.name for p in set(out_dir.glob('*.zip')) - before)})")
    for python in validate_with:
        for z in zips:
            run_blender_ext(["validate", str(z)], python=python)
        print(f"validated by Blender {blender_ext_script(python)[0].parts[-6]}'s packager ({python})")
    return zips


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="build_extension.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--platforms", nargs="+", default=list(DEFAULT_PLATFORMS), choices=sorted(PLATFORM_TAGS),
                    help="Blender platforms to bundle wheels for (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=REPO / "dist", help="output folder (default: dist/)")
    ap.add_argument("--split-platforms", action="store_true", help="one zip per platform")
    ap.add_argument("--python-versions", nargs="+", default=list(PYTHON_VERSIONS), metavar="3.X",
                    help="Blender Pythons to bundle wheels for (default: %(default)s)")
    ap.add_argument("--validate-with", action="append", default=[], metavar="PYTHON",
                    help="also validate the zip(s) with the packager of this interpreter's bpy (repeatable)")
    ap.add_argument("--wheel-cache", type=Path, default=REPO / "cache" / "wheels")
    ap.add_argument("--offline", action="store_true", help="use only wheels already in the cache")
    args = ap.parse_args(argv)
    try:
        zips = build(args.platforms, args.out, split_platforms=args.split_platforms,
                     pythons=args.python_versions, wheel_cache=args.wheel_cache, offline=args.offline,
                     validate_with=args.validate_with)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for z in zips:
        print(f"{z}  {z.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
