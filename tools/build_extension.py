"""Assemble the MotionReFit Blender extension zip without a Blender binary.

Usage::

    .venv/bin/python tools/build_extension.py [--platforms linux-x64 windows-x64 macos-arm64] [--out dist/]
                                              [--split-platforms] [--wheel-cache DIR] [--offline]

Steps:

1. Stage the zip root in ``cache/extension-build/motionrefit/``: the ``motionrefit_addon/`` package (its
   ``__init__.py`` becomes the zip's ``__init__.py``; the shipped ``weights/`` come with it), the repository's
   ``blender_manifest.toml`` with generated ``platforms`` and ``wheels`` lists, and ``wheels/``.
2. Wheels: ``onnxruntime`` and ``tokenizers`` (versions pinned in ``requirements/runtime.txt``) for every
   requested platform, plus onnxruntime's small dependencies (``flatbuffers``, ``packaging``, ``protobuf``),
   fetched with ``pip download --only-binary=:all: --python-version 3.11 --platform ...`` into the ignored
   ``cache/wheels/`` (reused on later runs). Never bundled: ``numpy`` (Blender ships its own; a bundled copy
   would shadow it for every add-on), ``usd-core`` (would shadow Blender's own ``pxr``), and tokenizers'
   ``huggingface-hub`` (only used to download from the Hub, which the extension never does; ``tokenizers``
   imports and runs without it).
3. Run Blender's own packager, ``bl_pkg/cli/blender_ext.py build`` from the installed ``bpy`` wheel, with
   Blender's tag list, which validates the manifest and writes ``dist/motionrefit-<version>.zip`` (or one zip
   per platform with ``--split-platforms``).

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
PYTHON_VERSION = "3.11"

#: Blender platform -> pip ``--platform`` tags to accept, most specific first.
PLATFORM_TAGS: dict[str, tuple[str, ...]] = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "windows-x64": ("win_amd64",),
    "windows-arm64": ("win_arm64",),
    "macos-arm64": ("macosx_14_0_arm64", "macosx_11_0_arm64", "macosx_10_12_universal2",
                    "macosx_10_9_universal2"),
    # onnxruntime 1.32 publishes no macOS x86-64 wheel: building for it fails with a clear message.
    "macos-x64": ("macosx_14_0_x86_64", "macosx_11_0_x86_64", "macosx_10_12_universal2",
                  "macosx_10_9_universal2"),
}
DEFAULT_PLATFORMS = ("linux-x64", "windows-x64", "macos-arm64")
#: The runtime packages bundled as wheels; versions come from requirements/runtime.txt.
RUNTIME_PACKAGES = ("onnxruntime", "tokenizers")
#: onnxruntime's required dependencies (pure Python or abi3), pinned to the tested versions.
DEPENDENCY_PINS = {"flatbuffers": "26.12.11", "packaging": "26.4", "protobuf": "7.37.0"}
NEVER_BUNDLE = ("numpy", "usd-core", "usd_core", "huggingface-hub", "huggingface_hub", "bpy")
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
    reqs = [f"{name}=={ver}" for name, ver in runtime_pins().items()]
    reqs += [f"{name}=={ver}" for name, ver in DEPENDENCY_PINS.items()]
    return reqs


def _wheel_name(filename: str) -> str:
    return filename.split("-")[0].lower().replace("_", "-")


def download_wheels(platform: str, cache: Path, *, offline: bool = False) -> list[Path]:
    """Wheels for one Blender ``platform`` (e.g. ``linux-x64``), downloaded into ``cache/<platform>/``."""
    if platform not in PLATFORM_TAGS:
        raise BuildError(f"unknown platform {platform!r}; choose from {', '.join(PLATFORM_TAGS)}")
    dest = cache / platform
    dest.mkdir(parents=True, exist_ok=True)
    reqs = wheel_requirements()
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
           "--python-version", PYTHON_VERSION, "--implementation", "cp", "--dest", str(dest)]
    for tag in PLATFORM_TAGS[platform]:
        cmd += ["--platform", tag]
    if offline:
        cmd += ["--no-index", "--find-links", str(dest)]
    cmd += reqs
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        hint = (" (onnxruntime publishes no macOS x86-64 wheel for this version)"
                if platform == "macos-x64" else "")
        raise BuildError(f"pip could not fetch the wheels for {platform}{hint}:\n{proc.stderr.strip()[-2000:]}\n"
                         "Check network access to PyPI, or run once online so the cache is filled.")
    wanted = {_wheel_name(r.split("==")[0]): r.split("==")[1] for r in reqs}
    picked: list[Path] = []
    for name, version in wanted.items():
        hits = sorted(p for p in dest.glob("*.whl")
                      if _wheel_name(p.name) == name and p.name.split("-")[1] == version
                      and _fits_platform(p.name, platform))
        if not hits:
            raise BuildError(f"no {name}=={version} wheel for {platform} in {dest}")
        picked.append(hits[-1])
    for p in picked:
        if _wheel_name(p.name) in NEVER_BUNDLE:
            raise BuildError(f"refusing to bundle {p.name}: it would shadow Blender's own copy")
    return picked


def _fits_platform(filename: str, platform: str) -> bool:
    tag = filename[:-4].split("-")[-1]
    return tag == "any" or any(t in tag.split(".") for t in PLATFORM_TAGS[platform])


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


def blender_ext_script() -> tuple[Path, Path]:
    """``(blender_ext.py, tags.py)`` from the installed ``bpy`` wheel (located without importing bpy)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the 'bpy' module is not installed in this Python; run the build with .venv/bin/python "
                         "(pip install bpy==5.0.1), whose wheel contains Blender's extension packager")
    root = Path(list(spec.submodule_search_locations)[0])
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


def run_blender_ext(args: list[str]) -> str:
    script, tags = blender_ext_script()
    cmd = [sys.executable, str(script), *args]
    if args and args[0] in ("build", "validate") and tags.is_file():
        cmd.insert(3, f"--valid-tags={tags}")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise BuildError(f"Blender's packager failed ({' '.join(args[:1])}):\n{out}")
    return out


def build(platforms: list[str], out_dir: Path, *, split_platforms: bool = False,
          wheel_cache: Path = REPO / "cache" / "wheels", offline: bool = False,
          stage_dir: Path = REPO / "cache" / "extension-build" / "motionrefit") -> list[Path]:
    """Build the extension; returns the written zip path(s)."""
    if not platforms:
        raise BuildError("give at least one platform")
    wheels: dict[str, Path] = {}
    for platform in platforms:
        for w in download_wheels(platform, wheel_cache, offline=offline):
            wheels.setdefault(w.name, w)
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
    return zips


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="build_extension.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--platforms", nargs="+", default=list(DEFAULT_PLATFORMS), choices=sorted(PLATFORM_TAGS),
                    help="Blender platforms to bundle wheels for (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=REPO / "dist", help="output folder (default: dist/)")
    ap.add_argument("--split-platforms", action="store_true", help="one zip per platform")
    ap.add_argument("--wheel-cache", type=Path, default=REPO / "cache" / "wheels")
    ap.add_argument("--offline", action="store_true", help="use only wheels already in the cache")
    args = ap.parse_args(argv)
    try:
        zips = build(args.platforms, args.out, split_platforms=args.split_platforms,
                     wheel_cache=args.wheel_cache, offline=args.offline)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for z in zips:
        print(f"{z}  {z.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
