"""``python -m exporter check``: every parity check against the shipped files, as one table.

Rows: the manifest (schema, size and sha256 of every file), the text encoder (cosine >= 0.999 against
torch float32 on the 50 fixed instructions, identical token ids), and, when they ship, the denoiser
and the coordinator against the torch checkpoint they were exported from (located through the
manifest's ``export.checkpoint`` path, or ``--checkpoints``; its sha256 must match). A network whose
checkpoint is not on this machine is reported ``SKIP`` (not a failure: the check cannot run);
anything that runs and misses its tolerance is ``FAIL`` and the command exits 1.
"""
from __future__ import annotations

from pathlib import Path

from motionrefit_addon.core.diffusion import NoiseSchedule
from motionrefit_addon.core.weights import WeightsError, load_manifest, sha256_of

REPO = Path(__file__).resolve().parents[1]


def _find_checkpoint(manifest, override: Path | None) -> tuple[Path | None, str]:
    info = manifest.export.get("checkpoint") or {}
    if override is not None:
        candidate = override / "last.pt" if Path(override).is_dir() else Path(override)
    elif info.get("path"):
        candidate = Path(info["path"])
        candidate = candidate if candidate.is_absolute() else REPO / candidate
    else:
        return None, "the manifest names no checkpoint"
    if not candidate.is_file():
        return None, f"checkpoint {candidate} not found (pass --checkpoints DIR)"
    if info.get("sha256") and sha256_of(candidate) != info["sha256"]:
        return None, f"checkpoint {candidate} is not the one exported (sha256 differs; re-export or pass the right one)"
    return candidate, ""


def run_checks(weights: Path, checkpoints: Path | None = None, *, latency: bool = True) -> bool:
    """Print the parity table for the weights folder; True when nothing failed."""
    from . import text_encoder as te

    rows: list[tuple[str, str, str]] = []
    failed = False
    try:
        manifest = load_manifest(weights)
    except WeightsError as exc:
        print(f"{'manifest':14s} FAIL  {exc}")
        return False
    rows.append(("manifest", "PASS", f"{len(manifest.files)} files, sha256 verified, model_version {manifest.model_version!r}"))

    parity = te.text_parity(manifest.path("text_encoder"), manifest.path("tokenizer"), "text_encoder",
                            repeats=20 if latency else 0)
    rows.append(("text_encoder", "PASS" if parity.ok else "FAIL", parity.row()))
    failed |= not parity.ok

    if manifest.has("denoiser") or manifest.has("coordinator"):
        from . import networks

        ck_path, why = _find_checkpoint(manifest, checkpoints)
        if ck_path is None:
            for role in ("denoiser", "part_head", "coordinator"):
                if manifest.has(role):
                    rows.append((role, "SKIP", why))
        else:
            ck, _ = networks.load_checkpoint(ck_path)
            den, coord = networks.build_networks(ck)
            # the constants the add-on decodes with must be the checkpoint's (normaliser layout included)
            want = networks.manifest_fields(ck, ck_path)["constants"]
            same = all(manifest.constants.get(k) == v for k, v in want.items())
            rows.append(("constants", "PASS" if same else "FAIL",
                         "normaliser and diffusion schedule equal the checkpoint's" if same else
                         "the manifest's normaliser/diffusion differ from the checkpoint's: re-export"))
            failed |= not same
            diffusion = {k: v for k, v in (manifest.constants.get("diffusion") or {}).items() if k != "prediction"}
            schedule = NoiseSchedule.from_dict(diffusion)
            if manifest.has("denoiser"):
                p = networks.denoiser_parity(den, manifest.path("denoiser"), schedule)
                rows.append(("denoiser", "PASS" if p.ok else "FAIL", p.row()))
                failed |= not p.ok
            if manifest.has("part_head"):
                if den.part_head is None:
                    rows.append(("part_head", "FAIL", "the manifest lists a part head but the checkpoint's denoiser has none"))
                    failed = True
                else:
                    p = networks.part_head_parity(den, manifest.path("part_head"))
                    rows.append(("part_head", "PASS" if p.ok else "FAIL", p.row()))
                    failed |= not p.ok
            if manifest.has("coordinator"):
                p = networks.coordinator_parity(coord, manifest.path("coordinator"), schedule,
                                                gradient=manifest.coordinator_gradient)
                rows.append(("coordinator", "PASS" if p.ok else "FAIL", p.row()))
                failed |= not p.ok
    total = sum(f.bytes for f in manifest.files.values())
    rows.append(("folder size", "PASS" if total <= 60e6 else "FAIL", f"{total / 1e6:.2f} MB (limit 60 MB)"))
    failed |= total > 60e6
    for name, status, detail in rows:
        print(f"{name:14s} {status:4s}  {detail}")
    return not failed
