"""The shipped weights: manifest schema, sha256 verification and safe ONNX session creation.

The add-on's ``weights/`` folder holds ``manifest.json`` plus the files it names. Schema
(``format_version`` 1; JSON object):

``format_version``  int, currently ``1``. A loader refuses other versions.
``model_version``   str, free-form identifier of the exported networks (e.g.
                    ``"text-only"`` or ``"step-20000"``); shown in the UI and bug reports.
``files``           ``{role: {"path": str, "sha256": str (64 hex), "bytes": int}}`` with
                    ``path`` relative to the folder. Roles: ``text_encoder`` (ONNX, inputs
                    ``input_ids``/``attention_mask`` int64 ``(B,S)`` -> ``embedding`` ``(B,384)``),
                    ``tokenizer`` (``tokenizers`` JSON), and, once trained, ``denoiser`` (ONNX:
                    ``x_t, original (B,16,84)``, ``t (B,)`` float32 step, ``text (B,384)``,
                    ``progress (B,)`` -> ``prediction (B,16,84)``) and ``coordinator`` (ONNX:
                    ``x (B,16,84)``, ``t (B,)`` -> ``score (B,)`` natural probability, ``grad (B,16,84)``
                    = d sum(score)/dx or d sum(logit)/dx, see ``constants.coordinator_gradient``), and for model v2 ``part_head`` (ONNX: ``text (B,384)`` ->
                    ``parts (B,5)`` probabilities, in the order of ``constants.edit_parts``).
                    Required roles: :data:`REQUIRED_ROLES`.
``constants``       ``fps`` (10, model frame rate), ``window`` (16), ``context`` (2),
                    ``keypoints`` (the 28 SMPL-X joint names in feature order),
                    ``feature_layout`` (``"joint-major xyz"``: keypoint ``j`` is channels
                    ``3j..3j+2``), ``normalizer`` (``{"lo": [3], "hi": [3]}`` metres, or
                    ``null`` before a denoiser is exported), ``diffusion`` (the parameters
                    :meth:`core.diffusion.NoiseSchedule.from_dict` takes plus ``prediction``
                    ``"x0"``/``"eps"``, or ``null`` before a denoiser is exported),
                    ``text_dim`` (384), ``text_max_tokens`` (128), and, with a coordinator,
                    optionally ``coordinator_gradient``: what its ``grad`` output differentiates and so
                    which guidance rule the sampler runs (:data:`COORDINATOR_GRADIENTS`): ``"logit"``
                    (model v2's rule, :mod:`core.guidance`) or ``"probability"`` (the first rule; what a
                    manifest without the key means, so weights exported before the key keep their behaviour).
``sampler_defaults`` ``{"steps", "guidance", "coordinator_strength", "coordinator_steps"}``, optionally
                    ``root_guidance`` (guidance on the pelvis channels; absent: as ``guidance``), when
                    the coordinator was trained at low noise only ``coordinator_t_max`` (largest
                    diffusion step it guides at), and ``sampler`` (the step rule, ``"ddim"`` or
                    ``"ddpm"``, :mod:`core.schedulers`; absent: ``"ddim"``) (``{}`` before a denoiser
                    is exported). They are the defaults of :class:`core.settings.EditSettings`.
``export``          optional free-form provenance (exporter variant, parity figures).

:func:`load_manifest` checks the schema and every file's size and sha256 and raises
:class:`WeightsError` (naming the file, what is wrong and how to fix it). :func:`open_session`
creates an onnxruntime CPU session and turns a load failure (e.g. a corrupt file) into a
:class:`WeightsError` too. numpy-free, torch-free; onnxruntime is imported lazily.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
ROLES = ("text_encoder", "tokenizer", "denoiser", "coordinator", "part_head")
REQUIRED_ROLES = ("text_encoder", "tokenizer")
DEFAULT_FOLDER = Path(__file__).resolve().parents[1] / "weights"
#: what a coordinator graph's ``grad`` output differentiates (``constants.coordinator_gradient``): the natural
#: probability (the first guidance rule) or the logit (model v2's rule, :mod:`core.guidance`)
COORDINATOR_GRADIENTS = ("probability", "logit")
#: the convention of a manifest that does not say (every export before the key existed)
LEGACY_COORDINATOR_GRADIENT = "probability"

_FIX = (
    "Reinstall the MotionReFit extension, or (developers) re-run `python -m exporter all "
    "--checkpoints DIR --out motionrefit_addon/weights` (`python -m exporter text` for the text encoder)."
)


class WeightsError(RuntimeError):
    """A shipped weights file is missing, altered, unreadable or does not load.

    ``path`` is the offending file (or the manifest), ``problem`` a short keyword
    (``missing``, ``hash mismatch``, ``size mismatch``, ``unreadable``, ``invalid manifest``,
    ``does not load``)."""

    def __init__(self, path: Path | str, problem: str, detail: str = ""):
        self.path = Path(path)
        self.problem = problem
        message = f"MotionReFit weights file {self.path} {problem}"
        if detail:
            message += f": {detail}"
        super().__init__(f"{message}. {_FIX}")


@dataclass(frozen=True)
class WeightFile:
    role: str
    path: Path          #: absolute path
    sha256: str
    bytes: int


@dataclass(frozen=True)
class Manifest:
    folder: Path
    format_version: int
    model_version: str
    files: dict[str, WeightFile]
    constants: dict[str, Any]
    sampler_defaults: dict[str, Any] = field(default_factory=dict)
    export: dict[str, Any] = field(default_factory=dict)

    def path(self, role: str) -> Path:
        """Absolute path of the file with ``role``; :class:`WeightsError` if not shipped."""
        if role not in self.files:
            raise WeightsError(self.folder / MANIFEST_NAME, "has no entry", f"role {role!r} is not shipped (the network may not be trained/exported yet)")
        return self.files[role].path

    def has(self, role: str) -> bool:
        return role in self.files

    @property
    def coordinator_gradient(self) -> str:
        """What the coordinator graph's ``grad`` differentiates (one of :data:`COORDINATOR_GRADIENTS`)."""
        return self.constants.get("coordinator_gradient") or LEGACY_COORDINATOR_GRADIENT


def sha256_of(path: Path | str, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def file_entry(folder: Path | str, path: Path | str) -> dict[str, Any]:
    """The manifest ``files`` entry for ``path`` (relative to ``folder`` in the result)."""
    folder, path = Path(folder), Path(path)
    return {"path": path.relative_to(folder).as_posix(), "sha256": sha256_of(path), "bytes": path.stat().st_size}


def _short(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (str, int, float, bool, type(None))) else type(value).__name__
    return text if len(text) <= 40 else text[:40] + "..."


def _require(cond: bool, manifest_path: Path, detail: str) -> None:
    if not cond:
        raise WeightsError(manifest_path, "is an invalid manifest", detail)


def load_manifest(folder: Path | str | None = None, *, verify: bool = True,
                  required: tuple[str, ...] = REQUIRED_ROLES) -> Manifest:
    """Read ``folder/manifest.json`` (default: the add-on's ``weights/``) and verify its files.

    With ``verify`` every file's size and sha256 must match the manifest; ``required``: the roles that
    must be listed (the evaluation's ablation folders ship a denoiser without a text encoder). Raises
    :class:`WeightsError` naming the offending file.
    """
    folder = Path(folder) if folder is not None else DEFAULT_FOLDER
    mpath = folder / MANIFEST_NAME
    if not mpath.is_file():
        raise WeightsError(mpath, "is missing")
    try:
        data = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(mpath, "is unreadable", str(exc)) from exc
    except RecursionError:
        raise WeightsError(mpath, "is unreadable", "JSON nested too deeply") from None
    _require(isinstance(data, dict), mpath, "top level is not a JSON object")
    version = data.get("format_version")
    _require(type(version) is int and version == FORMAT_VERSION, mpath,
             f"format_version is {version!r}, this add-on reads {FORMAT_VERSION}")
    files = data.get("files")
    _require(isinstance(files, dict), mpath, "'files' is not an object")
    for role in required:
        _require(role in files, mpath, f"required role {role!r} is absent from 'files'")
    constants = data.get("constants")
    _require(isinstance(constants, dict), mpath, "'constants' is not an object")
    for key in ("fps", "window", "context", "keypoints", "feature_layout", "text_dim"):
        _require(key in constants, mpath, f"constants.{key} is absent")
    for key in ("fps", "window", "context", "text_dim", "text_max_tokens"):
        if key in constants:
            value = constants[key]
            _require(type(value) in (int, float) and math.isfinite(value) and value > 0, mpath,
                     f"constants.{key} must be a positive number, got {_short(value)}")
    _require(isinstance(constants["keypoints"], list) and all(isinstance(k, str) for k in constants["keypoints"]),
             mpath, f"constants.keypoints must be a list of joint names, got {_short(constants['keypoints'])}")
    for key in ("normalizer", "diffusion"):
        _require(constants.get(key) is None or isinstance(constants[key], dict), mpath,
                 f"constants.{key} must be an object or null, got {_short(constants.get(key))}")
    gradient = constants.get("coordinator_gradient")
    _require(gradient is None or gradient in COORDINATOR_GRADIENTS, mpath,
             f"constants.coordinator_gradient must be one of {', '.join(map(repr, COORDINATOR_GRADIENTS))}, "
             f"got {_short(gradient)}")
    for key in ("sampler_defaults", "export"):
        _require(data.get(key) is None or isinstance(data[key], dict), mpath,
                 f"'{key}' must be an object, got {_short(data.get(key))}")
    entries: dict[str, WeightFile] = {}
    for role, entry in files.items():
        _require(role in ROLES, mpath, f"unknown role {role!r} (known: {', '.join(ROLES)})")
        _require(isinstance(entry, dict) and {"path", "sha256", "bytes"} <= set(entry), mpath,
                 f"files.{role} needs path, sha256 and bytes")
        _require(isinstance(entry["path"], str) and entry["path"].strip() != "", mpath,
                 f"files.{role}.path must be a file name, got {_short(entry['path'])}")
        rel = Path(entry["path"])
        _require(not rel.is_absolute() and ".." not in rel.parts, mpath, f"files.{role}.path must be inside the folder")
        digest = entry["sha256"]
        _require(isinstance(digest, str) and len(digest) == 64 and all(c in "0123456789abcdefABCDEF" for c in digest),
                 mpath, f"files.{role}.sha256 must be 64 hexadecimal digits, got {_short(digest)}")
        size = entry["bytes"]
        _require(type(size) is int and size >= 0, mpath,
                 f"files.{role}.bytes must be the file size as a whole number of bytes, got {_short(size)}")
        wf = WeightFile(role, folder / rel, digest.lower(), size)
        if verify:
            verify_file(wf)
        entries[role] = wf
    if "denoiser" in entries:
        for key in ("normalizer", "diffusion"):
            _require(isinstance(constants.get(key), dict), mpath, f"constants.{key} is required once a denoiser ships")
    return Manifest(
        folder=folder,
        format_version=version,
        model_version=str(data.get("model_version", "")),
        files=entries,
        constants=constants,
        sampler_defaults=dict(data.get("sampler_defaults") or {}),
        export=dict(data.get("export") or {}),
    )


def verify_file(wf: WeightFile) -> None:
    """Check that ``wf.path`` exists with the recorded size and sha256; else :class:`WeightsError`."""
    try:
        present = wf.path.is_file()
    except OSError as exc:  # e.g. a name too long for the file system
        raise WeightsError(wf.path, "is unreadable", exc.strerror or str(exc)) from None
    if not present:
        raise WeightsError(wf.path, "is missing", f"the manifest lists it as the {wf.role}")
    try:
        size = wf.path.stat().st_size
        digest = sha256_of(wf.path)
    except OSError as exc:
        raise WeightsError(wf.path, "is unreadable", str(exc)) from exc
    if size != wf.bytes:
        raise WeightsError(wf.path, "has a size mismatch", f"{size} bytes on disk, the manifest says {wf.bytes} (truncated or replaced file)")
    if digest != wf.sha256:
        raise WeightsError(wf.path, "has a hash mismatch", f"sha256 {digest}, the manifest says {wf.sha256} (altered or corrupt file)")


def open_session(path: Path | str, *, threads: int = 1):
    """An onnxruntime CPU ``InferenceSession`` for ``path``; a file that fails to load raises
    :class:`WeightsError` (``does not load``) instead of onnxruntime's own exception."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise WeightsError(path, "is missing")
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    # Worker threads that spin while idle steal the cores Blender (and the other thread) need;
    # measured here: 19 ms -> 7.4 ms per denoiser call with 2 threads on a busy machine.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises several private exception types
        raise WeightsError(path, "does not load", f"onnxruntime: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from exc
