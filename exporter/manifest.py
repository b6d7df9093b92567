"""Write ``manifest.json`` (schema in :mod:`motionrefit_addon.core.weights`) for an export folder.

:func:`update_manifest` merges: roles already listed in an existing manifest are kept (and
re-hashed) unless replaced, so ``python -m exporter text`` does not drop a shipped denoiser.
The JSON is written with sorted keys and a trailing newline, so an unchanged export gives a
byte-identical manifest.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from motionrefit_addon.core import axes, skeleton, windows
from motionrefit_addon.core.text import MAX_TOKENS, TEXT_DIM
from motionrefit_addon.core.weights import FORMAT_VERSION, MANIFEST_NAME, ROLES, file_entry

FEATURE_LAYOUT = "joint-major xyz"


def base_constants() -> dict[str, Any]:
    """The constants every manifest carries (from the core modules, never typed twice)."""
    return {
        "fps": int(axes.MODEL_FPS) if float(axes.MODEL_FPS).is_integer() else axes.MODEL_FPS,
        "window": windows.WINDOW,
        "context": windows.CONTEXT,
        "keypoints": list(skeleton.KEYPOINT_NAMES),
        "feature_layout": FEATURE_LAYOUT,
        "normalizer": None,
        "diffusion": None,
        "text_dim": TEXT_DIM,
        "text_max_tokens": MAX_TOKENS,
    }


def _read(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST_NAME
    if path.is_file():
        return json.loads(path.read_text(encoding="utf-8"))
    return {}


def update_manifest(
    folder: Path | str,
    roles: dict[str, str],
    *,
    model_version: str | None = None,
    constants: dict[str, Any] | None = None,
    sampler_defaults: dict[str, Any] | None = None,
    export_info: dict[str, Any] | None = None,
    drop_roles: tuple[str, ...] = (),
    replace_sampler_defaults: bool = False,
) -> Path:
    """Rewrite ``folder/manifest.json``: ``roles`` maps role -> file name (relative to ``folder``)
    for the files just written; other roles of the old manifest are kept if their files exist, except
    ``drop_roles`` (their files are deleted: e.g. a part head that no longer belongs to the new denoiser).
    ``constants``/``export_info`` are merged over the old values; ``sampler_defaults`` too, or replace them
    (``replace_sampler_defaults``: a new denoiser brings all of its own, no stale key of the old one stays)."""
    folder = Path(folder)
    old = _read(folder)
    files: dict[str, str] = {}
    for role, entry in (old.get("files") or {}).items():
        if role in drop_roles:
            stale = folder / entry["path"]
            if stale.is_file():
                stale.unlink()
            continue
        if role in ROLES and (folder / entry["path"]).is_file():
            files[role] = entry["path"]
    for role, rel in roles.items():
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; known roles: {', '.join(ROLES)}")
        files[role] = rel
    merged_constants = base_constants()
    merged_constants.update({k: v for k, v in (old.get("constants") or {}).items()
                             if k in ("normalizer", "diffusion", "edit_parts", "coordinator_gradient")
                             and not (k == "edit_parts" and "part_head" in drop_roles)})
    merged_constants.update(constants or {})
    defaults = {} if replace_sampler_defaults else dict(old.get("sampler_defaults") or {})
    defaults.update(sampler_defaults or {})
    info = dict(old.get("export") or {})
    if replace_sampler_defaults:          # the record of changes to the old defaults goes with them
        info.pop("sampler_defaults_changes", None)
    info.update(export_info or {})
    manifest = {
        "format_version": FORMAT_VERSION,
        "model_version": model_version if model_version is not None else old.get("model_version", "text-only"),
        "files": {role: file_entry(folder, folder / rel) for role, rel in sorted(files.items())},
        "constants": merged_constants,
        "sampler_defaults": defaults,
        "export": info,
    }
    path = folder / MANIFEST_NAME
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True, ensure_ascii=False) + "\n", encoding="utf-8")
    return path
