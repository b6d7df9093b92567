"""``python -m exporter {text,denoiser,coordinator,all,check}``: export the ONNX weights and check parity.

* ``text --out motionrefit_addon/weights``: the MiniLM text encoder + tokenizer (``--compare DIR``
  instead measures every quantisation variant into ``DIR`` and prints the table).
* ``denoiser|coordinator|all --checkpoints DIR --out motionrefit_addon/weights``: the networks from
  ``DIR/last.pt`` (``all`` also exports the text encoder); ``denoiser --compare DIR`` measures the
  fp16 / int8 variants instead. The coordinator's gradient is of its logit (``--gradient logit``, the default;
  ``probability``: the first guidance rule's convention). ``coordinator --checkpoints models/state/v3.pt
  --values-from motionrefit_addon/weights --out DIR`` re-exports the shipped coordinator itself (its float32
  weights read back from the shipped graph) into ``DIR`` (a copy of the shipped folder).
* ``check [--weights motionrefit_addon/weights]``: re-runs every parity check against the shipped
  files, prints a table, exits 1 if one fails.
* ``defaults --set guidance=1.5 --why "..." [--weights DIR]``: change the sampler defaults of exported weights
  (the values an edit runs with unless the user sets them; the panel greys them in) without re-exporting a
  network; each change and its reason are recorded in the manifest's ``export.sampler_defaults_changes``.

Every export verifies its parity before writing the manifest and exits 1 on a failed check.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import sys
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "motionrefit_addon" / "weights"


def _text(out: Path) -> bool:
    from . import text_encoder as te
    from .manifest import update_manifest

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out, prefix=".staging-") as staging:
        staged = te.export_text_encoder(Path(staging))
        parity = te.text_parity(*staged, te.SHIPPED_VARIANT)
        print(parity.row())
        if not parity.ok:
            print(f"text encoder parity FAILED (need min cosine >= {te.MIN_COSINE}); shipped files left unchanged",
                  file=sys.stderr)
            return False
        onnx_path, tok_path = out / staged[0].name, out / staged[1].name
        os.replace(staged[0], onnx_path)
        os.replace(staged[1], tok_path)
    update_manifest(out, {"text_encoder": te.TEXT_ENCODER_FILE, "tokenizer": te.TOKENIZER_FILE},
                    export_info={"text_encoder": te.export_info(parity)})
    print(f"wrote {onnx_path} ({onnx_path.stat().st_size / 1e6:.2f} MB), {tok_path}, {out / 'manifest.json'}")
    return True


def _networks(which: list[str], checkpoints: Path, out: Path, gradient: str | None = None,
              values_from: Path | None = None) -> bool:
    from . import networks

    return networks.export_from_checkpoint(checkpoints, out, which, gradient=gradient, values_from=values_from)


def _check(weights: Path, checkpoints: Path | None) -> bool:
    from .check import run_checks

    return run_checks(weights, checkpoints)


def set_sampler_defaults(weights: Path, changes: dict, why: str) -> dict:
    """Set ``changes`` (manifest ``sampler_defaults`` keys, :data:`core.settings.MANIFEST_KEYS`) in
    ``weights/manifest.json``, checked as the add-on will read them (:meth:`EditSettings.from_defaults`), and append
    ``{"set", "was", "why"}`` to ``export.sampler_defaults_changes``. Returns the new ``sampler_defaults``."""
    from motionrefit_addon.core.errors import SettingsError
    from motionrefit_addon.core.settings import MANIFEST_KEYS, EditSettings
    from motionrefit_addon.core.weights import load_manifest

    from .manifest import update_manifest

    unknown = set(changes) - set(MANIFEST_KEYS)
    if unknown:
        raise SystemExit(f"unknown sampler default(s) {', '.join(sorted(unknown))}; known: {', '.join(MANIFEST_KEYS)}")
    if not why.strip():
        raise SystemExit("--why must say why the defaults change (it is recorded in the manifest)")
    manifest = load_manifest(weights, required=("denoiser",))
    old = dict(manifest.sampler_defaults)
    new = {**old, **changes}
    try:
        EditSettings.from_defaults(new)
    except SettingsError as exc:
        raise SystemExit(f"not changed: {exc}") from None
    history = list((manifest.export or {}).get("sampler_defaults_changes") or [])
    history.append({"set": dict(changes), "was": {k: old.get(k) for k in changes}, "why": why.strip()})
    update_manifest(weights, {}, sampler_defaults=new, export_info={"sampler_defaults_changes": history})
    return new


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m exporter", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_text = sub.add_parser("text", help="export the MiniLM text encoder and tokenizer")
    p_text.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p_text.add_argument("--compare", type=Path, metavar="DIR",
                        help="measure every quantisation variant into DIR instead of exporting")
    for name in ("denoiser", "coordinator", "all"):
        p = sub.add_parser(name, help=f"export {'every network' if name == 'all' else 'the ' + name} from a checkpoint")
        p.add_argument("--checkpoints", type=Path, required=True, help="folder holding last.pt (python -m models.train)")
        p.add_argument("--out", type=Path, default=DEFAULT_OUT)
        if name == "denoiser":
            p.add_argument("--compare", type=Path, metavar="DIR",
                           help="measure fp32 / fp16 / int8 variants into DIR instead of exporting")
        if name != "denoiser":
            p.add_argument("--gradient", choices=("logit", "probability"), default=None,
                           help="what the coordinator graph's grad differentiates (default: logit, model v2's "
                                "guidance rule; recorded as constants.coordinator_gradient)")
        if name == "coordinator":
            p.add_argument("--values-from", type=Path, metavar="WEIGHTS",
                           help="read the coordinator's exact float32 weights back from WEIGHTS/coordinator.onnx "
                                "(--checkpoints, e.g. the float16 training state models/state/v3.pt, then only "
                                "names them): re-export a shipped coordinator in another convention")
    p_check = sub.add_parser("check", help="re-run every parity check against the shipped files")
    p_check.add_argument("--weights", type=Path, default=DEFAULT_OUT)
    p_check.add_argument("--checkpoints", type=Path, default=None,
                         help="checkpoint folder (default: the path recorded in the manifest)")
    p_def = sub.add_parser("defaults", help="change the sampler defaults of exported weights (no network re-export)")
    p_def.add_argument("--weights", type=Path, default=DEFAULT_OUT)
    p_def.add_argument("--set", action="append", required=True, metavar="KEY=VALUE",
                       help="a sampler_defaults key and its JSON value, e.g. guidance=1.5 (repeatable)")
    p_def.add_argument("--why", required=True, help="the reason, recorded in the manifest (e.g. the measurement)")
    args = parser.parse_args(argv)

    if args.command == "defaults":
        import json

        changes = {}
        for item in args.set:
            key, sep, value = item.partition("=")
            if not sep:
                parser.error(f"--set expects KEY=VALUE, got {item!r}")
            try:
                changes[key] = json.loads(value)
            except json.JSONDecodeError:
                parser.error(f"--set {key}: {value!r} is not a JSON value (a number, null, true/false)")
        new = set_sampler_defaults(args.weights, changes, args.why)
        print(f"sampler defaults of {args.weights}: {json.dumps(new, sort_keys=True)}")
        return 0

    if args.command == "text":
        if args.compare:
            from .text_encoder import compare_variants

            results = compare_variants(args.compare)
            return 0 if any(r.ok for r in results) else 1
        ok = _text(args.out)
    elif args.command == "check":
        ok = _check(args.weights, args.checkpoints)
    elif args.command == "denoiser" and args.compare:
        from . import networks
        from motionrefit_addon.core.diffusion import NoiseSchedule

        ck, _ = networks.load_checkpoint(args.checkpoints)
        den, _ = networks.build_networks(ck)
        diffusion = {k: v for k, v in ck["config"].get("diffusion", {}).items() if k != "prediction"}
        for result in networks.denoiser_variants(den, args.compare, NoiseSchedule.from_dict(diffusion)):
            print(result.row())
        ok = True
    else:
        which = ["denoiser", "coordinator"] if args.command == "all" else [args.command]
        ok = _networks(which, args.checkpoints, args.out, getattr(args, "gradient", None),
                       getattr(args, "values_from", None))
        if ok and args.command == "all":
            ok = _text(args.out)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
