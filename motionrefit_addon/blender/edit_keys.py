"""Keys an animator can keep: an edit written into a new action next to the source's own keys.

:func:`write_edit_channels` is the one place where the writers of edited actions (``action_io.write_action``
for SMPL-X armatures, ``rig_retarget.write_rig_action`` and ``write_rigify_fk_action`` for other rigs) turn an
edit's per-frame channel values into F-curves:

* a bone channel (its rotation, or its location) whose edited values stay within the tolerance of the
  source at every frame is not keyed: the source's F-curves are copied, key for key (frame, value,
  interpolation, handles and handle types, easing, keyframe type, extrapolation, simple modifiers);
  so is every curve the edit does not touch (other bones, custom properties);
* a changed channel keeps the source's keys outside the edited frame range and gets Bézier keys inside,
  reduced (:func:`..core.keys.reduce_keys`) to the tolerance: every frame of the range is within
  ``tolerance_deg`` (the bone's rotation) and ``tolerance_cm`` (its location) of the unreduced edit;
* at each end of the range the curve is joined to the source's keys by a key on the frame just outside
  (``first - 1``, ``last + 1``) with the source's value and tangent there: the source segment that runs
  across the boundary is cut there (de Casteljau, :func:`..core.keys.split_bezier`), so the curve outside
  the range keeps its exact shape. The only change to a source key outside the range is that cut: the
  last key before the range (first key after it) gets its handle that faced into the range shortened
  along its own direction, and automatic handle types on that key become ``ALIGNED`` (or ``FREE``) so
  Blender does not recompute them. Segments with other interpolations (``SINE``, ``ELASTIC``, ...) that
  cross a boundary are keyed on every whole frame up to it instead (``LINEAR``; exact on whole frames).
* a changed curve with modifiers (noise, cycles...) is re-keyed over the whole clip from its evaluated
  values (modifiers baked in; then frames outside the range are within the tolerance, not exact).

The seam is smooth: the edit already fades in and out inside the range (``core.engine.seam_weights``),
and the boundary key's inward handle continues the source's tangent.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import bpy

from ..core import keys as K
from . import compat

#: Per-key properties copied between F-curves: (name, values per key, dtype).
#: The handles come last: setting a handle type makes Blender recompute the handles.
KEY_PROPS = (("co", 2, np.float32), ("interpolation", 1, np.int32), ("handle_left_type", 1, np.int32),
             ("handle_right_type", 1, np.int32), ("easing", 1, np.int32), ("type", 1, np.int32),
             ("back", 1, np.float32), ("amplitude", 1, np.float32), ("period", 1, np.float32),
             ("handle_left", 2, np.float32), ("handle_right", 2, np.float32))
_EPS = 1e-4


def _enum(prop: str, name: str) -> int:
    return int(bpy.types.Keyframe.bl_rna.properties[prop].enum_items[name].value)


class _Enums:
    def __init__(self):
        self.bezier, self.linear, self.constant = (_enum("interpolation", n) for n in ("BEZIER", "LINEAR", "CONSTANT"))
        self.aligned, self.free, self.vector = (_enum("handle_left_type", n) for n in ("ALIGNED", "FREE", "VECTOR"))
        self.auto = {_enum("handle_left_type", n) for n in ("AUTO", "AUTO_CLAMPED")}
        self.keyframe = _enum("type", "KEYFRAME")
        self.easing_auto = _enum("easing", "AUTO")


@dataclass(frozen=True)
class KeyReduction:
    """How an edit is keyed: a bone channel that moves more than this from the source gets its own keys,
    reduced so that no frame of the range is further than this from the unreduced edit."""

    tolerance_deg: float = K.DEFAULT_TOLERANCE_DEG
    tolerance_cm: float = K.DEFAULT_TOLERANCE_CM

    #: Tolerance of plain numbers (custom properties such as Rigify's IK/FK switch).
    tolerance_scalar: float = 1e-3

    def tolerance(self, kind: str) -> float:
        if kind == "scalar":
            return self.tolerance_scalar
        return self.tolerance_cm if kind == "location" else self.tolerance_deg


@dataclass
class Channel:
    """One bone channel of an edit: ``values (F, C)`` at the clip's frames, in rotation mode ``kind``
    (or ``"location"``, with ``cm_per_unit``); ``source (F, C)``: the source action's values there
    (``None``: always key it). The values must be continuous with the source's at the range's ends
    (same quaternion hemisphere / Euler branch)."""

    bone: str
    prop: str
    kind: str
    values: np.ndarray
    source: np.ndarray | None = None
    cm_per_unit: float = 100.0
    group: str | None = None

    @property
    def data_path(self) -> str:
        return channel_path(self.bone, self.prop)


def channel_path(bone: str, prop: str) -> str:
    """The data path of a bone's property (``"location"``) or custom property (``'["IK_FK"]'``)."""
    path = compat.bone_data_path(bone, prop)
    return path.replace('"].[', '"][', 1) if prop.startswith("[") else path


@dataclass
class KeyReport:
    """What :func:`write_edit_channels` wrote (also stored on the action, ``motionrefit["keys"]``)."""

    channels_keyed: list = field(default_factory=list)     # "bone.prop" of the channels with new keys
    channels_copied: int = 0                              # edit channels whose source curves were copied
    range_frames: int = 0                                  # frames of the edited range
    range_keys: int = 0                                    # keys written inside it (all keyed curves)
    range_keys_unreduced: int = 0                          # what keying every frame would have written
    max_error_deg: float = 0.0
    max_error_cm: float = 0.0
    curves: int = 0
    keys: int = 0

    def as_dict(self) -> dict:
        return {"channels_keyed": len(self.channels_keyed), "channels_copied": self.channels_copied,
                "range_frames": self.range_frames, "range_keys": self.range_keys,
                "range_keys_unreduced": self.range_keys_unreduced,
                "max_error_deg": round(self.max_error_deg, 6), "max_error_cm": round(self.max_error_cm, 6),
                "curves": self.curves, "keys": self.keys}


# --------------------------------------------------------------------------------------
# Keys as arrays
# --------------------------------------------------------------------------------------
class _Keys:
    """The keys of one F-curve as arrays (one entry per key; ``co``/handles ``(n, 2)``)."""

    def __init__(self, n: int = 0):
        self.a = {p: np.zeros((n, w) if w > 1 else n, dtype=np.float64 if d == np.float32 else d)
                  for p, w, d in KEY_PROPS}

    @classmethod
    def read(cls, fc) -> "_Keys":
        n = len(fc.keyframe_points)
        out = cls(n)
        for prop, width, dtype in KEY_PROPS:
            buf = np.empty(n * width, dtype=dtype)
            fc.keyframe_points.foreach_get(prop, buf)
            out.a[prop] = (buf.reshape(n, width) if width > 1 else buf).astype(out.a[prop].dtype)
        return out

    def __len__(self):
        return len(self.a["co"])

    @property
    def x(self):
        return self.a["co"][:, 0]

    def take(self, index) -> "_Keys":
        out = _Keys()
        out.a = {p: v[index].copy() for p, v in self.a.items()}
        return out

    @staticmethod
    def concat(parts) -> "_Keys":
        out = _Keys()
        parts = [p for p in parts if len(p)]
        if parts:
            out.a = {p: np.concatenate([q.a[p] for q in parts]) for p in out.a}
        return out

    def write(self, fc) -> None:
        n = len(self)
        fc.keyframe_points.add(n)
        for prop, _, dtype in KEY_PROPS:
            fc.keyframe_points.foreach_set(prop, self.a[prop].astype(dtype).ravel())


def _new_keys(frames, values, left, right, enums: _Enums, ipo=None) -> _Keys:
    n = len(frames)
    k = _Keys(n)
    k.a["co"] = np.stack([frames, values], axis=-1)
    k.a["handle_left"], k.a["handle_right"] = left, right
    k.a["interpolation"][:] = enums.bezier if ipo is None else ipo
    k.a["handle_left_type"][:] = enums.aligned
    k.a["handle_right_type"][:] = enums.aligned
    k.a["easing"][:] = enums.easing_auto
    k.a["type"][:] = enums.keyframe
    k.a["back"][:] = 1.70158            # Blender's defaults for a new key
    k.a["amplitude"][:] = 0.8
    k.a["period"][:] = 4.1
    return k


def _fix_types(keys: _Keys, i: int, enums: _Enums) -> None:
    """Key ``i`` had a handle moved: automatic types would be recomputed by Blender, so they become
    ``ALIGNED`` (handles still collinear) or ``FREE``."""
    kinds = (int(keys.a["handle_left_type"][i]), int(keys.a["handle_right_type"][i]))
    if not any(t in enums.auto or t == enums.vector for t in kinds):
        return
    co, hl, hr = keys.a["co"][i], keys.a["handle_left"][i], keys.a["handle_right"][i]
    u, v = co - hl, hr - co
    cross = abs(u[0] * v[1] - u[1] * v[0])
    collinear = cross <= 1e-6 * max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12) and u @ v >= 0
    new = enums.aligned if collinear else enums.free
    keys.a["handle_left_type"][i] = keys.a["handle_right_type"][i] = new


# --------------------------------------------------------------------------------------
# Copying F-curves
# --------------------------------------------------------------------------------------
def _rna_copy(src, dst, skip=()) -> None:
    for prop in src.bl_rna.properties:
        ident = prop.identifier
        if ident in skip or ident == "rna_type" or prop.is_readonly or prop.type in ("POINTER", "COLLECTION"):
            continue
        try:
            setattr(dst, ident, getattr(src, ident))
        except (AttributeError, TypeError, ValueError):
            pass


def copy_modifiers(src, dst) -> None:
    """The F-curve modifiers of ``src`` onto ``dst`` (every plain setting; an envelope's control points)."""
    for mod in src.modifiers:
        new = dst.modifiers.new(mod.type)
        _rna_copy(mod, new, skip=("type", "active", "show_expanded"))
        if mod.type == "ENVELOPE":
            for point in mod.control_points:
                p = new.control_points.add(point.frame)
                p.min, p.max = point.min, point.max


def copy_curve_settings(src, dst) -> None:
    for name in ("extrapolation", "mute", "lock", "hide", "auto_smoothing", "color_mode", "color"):
        if hasattr(src, name):
            try:
                setattr(dst, name, getattr(src, name))
            except (AttributeError, TypeError, ValueError):
                pass


def copy_fcurve(src, dst) -> None:
    """``src``'s keys (every per-key property), settings and modifiers onto the new F-curve ``dst``.

    No ``dst.update()``: the keys are sorted and their handles are the ones Blender computed for ``src``;
    updating would re-align ``ALIGNED`` handles and move them by float rounding; for the same reason the
    curve's settings (their RNA updates recompute handles) and modifiers go first."""
    copy_curve_settings(src, dst)
    copy_modifiers(src, dst)
    _Keys.read(src).write(dst)


def bone_of(data_path: str) -> tuple[str | None, str]:
    """``(bone name, property)`` of a ``pose.bones["name"].prop`` path (``(None, path)`` for others)."""
    if not data_path.startswith('pose.bones["'):
        return None, data_path
    end = data_path.find('"]', 12)
    name = data_path[12:end].replace('\\"', '"').replace("\\\\", "\\")
    return name, data_path[end + 3:]


def group_name(fc, fallback: str) -> str:
    return fc.group.name if getattr(fc, "group", None) is not None else fallback


# --------------------------------------------------------------------------------------
# The seams
# --------------------------------------------------------------------------------------
def _outward_slope(keys: _Keys, i: int, side: str, enums: _Enums) -> float:
    """The source curve's tangent at key ``i`` on its ``side`` ("left": the segment before it)."""
    co = keys.a["co"][i]
    if side == "left":
        if i == 0:
            return 0.0
        prev = keys.a["co"][i - 1]
        ipo = int(keys.a["interpolation"][i - 1])
        h = co - keys.a["handle_left"][i]
    else:
        if i == len(keys) - 1:
            return 0.0
        prev = keys.a["co"][i + 1]
        ipo = int(keys.a["interpolation"][i])
        h = keys.a["handle_right"][i] - co
    if ipo == enums.constant:
        return 0.0
    if ipo == enums.linear or abs(h[0]) < 1e-9:
        return float((co[1] - prev[1]) / (co[0] - prev[0]))
    return float(h[1] / h[0])


class _Seam:
    """How one component curve meets the source at one end of the range: the source keys kept on that
    side (``keys``, outermost first for the left side), the extra whole-frame keys, and the boundary key's
    value, outward handle and tangent."""

    def __init__(self, frame, value, slope, outward=None, base=None, ipo=None):
        self.frame, self.value, self.slope = frame, value, slope
        self.outward = outward          # the boundary key's outward handle (None: along the slope)
        self.base = base                # a copied source key that sits on the boundary (a _Keys of 1)
        self.ipo = ipo                  # interpolation of the boundary key's outward segment (right side)
        self.kept = _Keys()
        self.extra = _Keys()


def _left_seam(keys: _Keys | None, frame: float, value: float, slope_hint: float, evaluate, enums) -> _Seam:
    if keys is None or len(keys) == 0:
        return _Seam(frame, value, 0.0)
    x = keys.x
    at = np.flatnonzero(np.abs(x - frame) <= _EPS)
    before = np.flatnonzero(x < frame - _EPS)
    after = np.flatnonzero(x > frame + _EPS)
    if len(at):
        i = int(at[0])
        seam = _Seam(frame, float(keys.a["co"][i, 1]), _outward_slope(keys, i, "left", enums),
                     outward=keys.a["handle_left"][i].copy(), base=keys.take([i]))
        seam.kept = keys.take(before)
        return seam
    if not len(before):   # extrapolated before the first key: the boundary key carries it on
        return _Seam(frame, value, slope_hint)
    kept = keys.take(before)
    s = len(kept) - 1
    ipo = int(kept.a["interpolation"][s])
    x_s, v_s = kept.a["co"][s]
    if not len(after):    # after the source's last key: extrapolation, a line
        slope = (value - v_s) / (frame - x_s)
        if ipo == enums.bezier:
            g = (frame - x_s) / 3.0
            kept.a["handle_right"][s] = (x_s + g, v_s + slope * g)
            _fix_types(kept, s, enums)
        seam = _Seam(frame, value, slope)
        seam.kept = kept
        return seam
    n = int(after[0])
    if ipo == enums.bezier:
        a, d, mid, _, _ = K.split_bezier(keys.a["co"][s], keys.a["handle_right"][s], keys.a["handle_left"][n],
                                         keys.a["co"][n], frame)
        kept.a["handle_right"][s] = a
        _fix_types(kept, s, enums)
        slope = (mid[1] - d[1]) / (mid[0] - d[0]) if mid[0] - d[0] > 1e-9 else slope_hint
        seam = _Seam(frame, float(mid[1]), float(slope), outward=d)
    elif ipo == enums.linear:
        x_n, v_n = keys.a["co"][n]
        slope = (v_n - v_s) / (x_n - x_s)
        seam = _Seam(frame, float(v_s + slope * (frame - x_s)), float(slope))
    elif ipo == enums.constant:
        seam = _Seam(frame, float(v_s), 0.0)
    else:                 # easing curves: whole frames up to the boundary, linear
        kept.a["interpolation"][s] = enums.linear
        fs = np.arange(np.floor(x_s) + 1.0, frame)
        vs = np.array([evaluate(f) for f in fs])
        left, right = K.bezier_handles(fs, vs[:, None], np.zeros((len(fs), 1)))
        seam = _Seam(frame, value, slope_hint)
        seam.extra = _new_keys(fs, vs, left[:, 0], right[:, 0], enums, ipo=enums.linear)
    seam.kept = kept
    return seam


def _right_seam(keys: _Keys | None, frame: float, value: float, slope_hint: float, evaluate, enums) -> _Seam:
    if keys is None or len(keys) == 0:
        return _Seam(frame, value, 0.0)
    x = keys.x
    at = np.flatnonzero(np.abs(x - frame) <= _EPS)
    before = np.flatnonzero(x < frame - _EPS)
    after = np.flatnonzero(x > frame + _EPS)
    if len(at):
        i = int(at[0])
        seam = _Seam(frame, float(keys.a["co"][i, 1]), _outward_slope(keys, i, "right", enums),
                     outward=keys.a["handle_right"][i].copy(), base=keys.take([i]))
        seam.kept = keys.take(after)
        return seam
    if not len(after):    # extrapolated after the last key
        return _Seam(frame, value, slope_hint)
    kept = keys.take(after)
    if not len(before):   # before the source's first key: extrapolation, a line
        x_e, v_e = kept.a["co"][0]
        slope = (v_e - value) / (x_e - frame)
        g = (x_e - frame) / 3.0   # the new boundary key's Bezier segment runs along that line
        kept.a["handle_left"][0] = (x_e - g, v_e - slope * g)
        _fix_types(kept, 0, enums)
        seam = _Seam(frame, value, slope, ipo=enums.bezier)
        seam.kept = kept
        return seam
    p = int(before[-1])
    ipo = int(keys.a["interpolation"][p])
    x_p, v_p = keys.a["co"][p]
    if ipo == enums.bezier:
        _, _, mid, e, c = K.split_bezier(keys.a["co"][p], keys.a["handle_right"][p], keys.a["handle_left"][int(after[0])],
                                         keys.a["co"][int(after[0])], frame)
        kept.a["handle_left"][0] = c
        _fix_types(kept, 0, enums)
        slope = (e[1] - mid[1]) / (e[0] - mid[0]) if e[0] - mid[0] > 1e-9 else slope_hint
        seam = _Seam(frame, float(mid[1]), float(slope), outward=e, ipo=enums.bezier)
    elif ipo == enums.linear:
        x_e, v_e = kept.a["co"][0]
        slope = (v_e - v_p) / (x_e - x_p)
        seam = _Seam(frame, float(v_p + slope * (frame - x_p)), float(slope), ipo=enums.linear)
    elif ipo == enums.constant:
        seam = _Seam(frame, float(v_p), 0.0, ipo=enums.constant)
    else:
        x_e = float(kept.a["co"][0, 0])
        fs = np.arange(frame + 1.0, np.ceil(x_e) - 0.5)
        vs = np.array([evaluate(f) for f in fs])
        left, right = K.bezier_handles(fs, vs[:, None], np.zeros((len(fs), 1)))
        seam = _Seam(frame, value, slope_hint, ipo=enums.linear)
        seam.extra = _new_keys(fs, vs, left[:, 0], right[:, 0], enums, ipo=enums.linear)
    seam.kept = kept
    return seam


def _boundary_key(seam: _Seam, inward, side: str, enums: _Enums) -> _Keys:
    """The key on the boundary frame: a copied source key (its inward handle replaced) or a new one."""
    if seam.base is not None:
        key = seam.base
    else:
        key = _new_keys(np.array([seam.frame]), np.array([seam.value]), np.zeros((1, 2)), np.zeros((1, 2)), enums)
        if seam.outward is None:
            g = abs(inward[0] - seam.frame)
            seam.outward = ((seam.frame - g, seam.value - seam.slope * g) if side == "left"
                            else (seam.frame + g, seam.value + seam.slope * g))
        key.a["handle_left" if side == "left" else "handle_right"][0] = seam.outward
    key.a["handle_right" if side == "left" else "handle_left"][0] = inward
    if side == "left":
        key.a["interpolation"][0] = enums.bezier
    elif seam.base is None and seam.ipo is not None:
        key.a["interpolation"][0] = seam.ipo
    _fix_types(key, 0, enums)
    return key


# --------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------
def write_edit_channels(writer, source_curves, frames, channels, *, edit_range=None,
                        reduction: KeyReduction | None = None) -> KeyReport:
    """Write an edit into ``writer`` (a fresh ``compat.FCurveWriter``); see the module docstring.

    * ``source_curves``: the source action's F-curves for the object (``compat.action_fcurves``), all copied
      except those of the channels given new keys; ``frames (F,)``: the clip's frame numbers;
    * ``channels``: :class:`Channel` values at those frames;
    * ``edit_range``: ``(first, last)`` frame numbers edited (inclusive; ``None``: the whole clip);
    * ``reduction``: tolerances (default :class:`KeyReduction`)."""
    reduction = reduction or KeyReduction()
    enums = _Enums()
    frames = np.asarray(frames, dtype=np.float64)
    F = len(frames)
    if edit_range is None:
        ia, ib = 0, F - 1
    else:
        ia = int(np.clip(np.searchsorted(frames, edit_range[0] - _EPS), 0, F - 1))
        ib = int(np.clip(np.searchsorted(frames, edit_range[1] + _EPS) - 1, ia, F - 1))
    report = KeyReport(range_frames=ib - ia + 1)
    by_key = {}
    for fc in source_curves:
        by_key.setdefault((fc.data_path, fc.array_index), fc)

    keyed = []
    for ch in channels:
        values = np.asarray(ch.values, dtype=np.float64)
        tol = reduction.tolerance(ch.kind)
        if ch.source is not None:
            err = K.channel_error(ch.kind, ch.cm_per_unit)(values, np.asarray(ch.source, dtype=np.float64))
            if float(err.max(initial=0.0)) <= tol:
                report.channels_copied += 1
                continue
        keyed.append(ch)
    replaced = {(ch.data_path, c) for ch in keyed for c in range(ch.values.shape[1])}
    for fc in source_curves:
        key = (fc.data_path, fc.array_index)
        if key in replaced or by_key.get(key) is not fc:
            continue
        bone = bone_of(fc.data_path)[0]
        copy_fcurve(fc, writer.new(fc.data_path, fc.array_index, group_name(fc, bone or "Object")))
        report.curves += 1
        report.keys += len(fc.keyframe_points)

    plans = [_plan_channel(ch, frames, ia, ib, by_key, enums) for ch in keyed]
    _reduce_plans(plans, reduction)
    for plan in plans:
        _emit_channel(writer, plan, frames, enums, report)
    return report


class _Plan:
    """One keyed channel on its way out: its seams and the frames (and values) the reducer works on."""

    def __init__(self, ch, curves, seams_l, seams_r, dom_frames, dom_values, prior, fixed, ia, ib):
        self.ch, self.curves = ch, curves
        self.seams_l, self.seams_r = seams_l, seams_r
        self.dom_frames, self.dom_values, self.prior, self.fixed = dom_frames, dom_values, prior, fixed
        self.ia, self.ib = ia, ib
        self.keep = self.slopes = self.error = None

    @property
    def batch_key(self):
        return (self.ch.kind, self.dom_values.shape[1], float(self.ch.cm_per_unit), self.dom_frames.tobytes())


def _plan_channel(ch: Channel, frames, ia, ib, by_key, enums) -> _Plan:
    values = np.asarray(ch.values, dtype=np.float64)
    F, C = values.shape
    curves = [by_key.get((ch.data_path, c)) for c in range(C)]
    static = values[0] if ch.source is None else np.asarray(ch.source, dtype=np.float64)[0]
    src = values if ch.source is None else np.asarray(ch.source, dtype=np.float64)
    if any(fc is not None and len(fc.modifiers) for fc in curves):   # modifiers: re-key the whole clip
        ia, ib = 0, F - 1
        curves = [None] * C
    src_keys = [_Keys.read(fc) if fc is not None and len(fc.keyframe_points) else None for fc in curves]

    def beyond(side):
        if side == "left":
            return ia > 0 or any(k is not None and (k.x < frames[ia] - _EPS).any() for k in src_keys)
        return ib < F - 1 or any(k is not None and (k.x > frames[ib] + _EPS).any() for k in src_keys)

    def source_at(i_frame, frame, c):
        if 0 <= i_frame < F and abs(frames[i_frame] - frame) < _EPS:
            return float(src[i_frame, c])
        fc = curves[c]
        return float(fc.evaluate(frame)) if fc is not None else float(static[c])

    def hint(i0, i1, c):   # the source's tangent from two neighbouring clip frames
        if 0 <= i0 < F and 0 <= i1 < F and i0 != i1:
            return float((src[i1, c] - src[i0, c]) / (frames[i1] - frames[i0]))
        return 0.0

    has_left, has_right = beyond("left"), beyond("right")
    left_frame, right_frame = frames[ia] - 1.0, frames[ib] + 1.0
    seams_l, seams_r = [], []
    for c in range(C):
        ev = curves[c].evaluate if curves[c] is not None else (lambda f, v=float(static[c]): v)
        if has_left:
            seams_l.append(_left_seam(src_keys[c], left_frame, source_at(ia - 1, left_frame, c),
                                      hint(ia - 2, ia - 1, c), ev, enums))
        if has_right:
            seams_r.append(_right_seam(src_keys[c], right_frame, source_at(ib + 1, right_frame, c),
                                       hint(ib + 1, ib + 2, c), ev, enums))
    dom_frames = frames[ia:ib + 1]
    dom_values = values[ia:ib + 1]
    if has_left:
        dom_frames = np.concatenate([[left_frame], dom_frames])
        dom_values = np.concatenate([[[s.value for s in seams_l]], dom_values])
    if has_right:
        dom_frames = np.concatenate([dom_frames, [right_frame]])
        dom_values = np.concatenate([dom_values, [[s.value for s in seams_r]]])
    prior = K.data_slopes(dom_frames, dom_values[None])[0]
    fixed = np.zeros(len(dom_frames), dtype=bool)
    if has_left:        # the boundary keys continue the source's tangent (a smooth seam)
        prior[0] = [s.slope for s in seams_l]
        fixed[0] = True
    if has_right:
        prior[-1] = [s.slope for s in seams_r]
        fixed[-1] = True
    return _Plan(ch, curves, seams_l if has_left else None, seams_r if has_right else None, dom_frames, dom_values,
                 prior, fixed, ia, ib)


def _reduce_plans(plans, reduction: KeyReduction) -> None:
    """Reduce the planned channels, one batch per kind of channel and frame set (the reducer is vectorised)."""
    batches: dict = {}
    for plan in plans:
        batches.setdefault(plan.batch_key, []).append(plan)
    for group in batches.values():
        first = group[0]
        reduced = K.reduce_keys(first.dom_frames, np.stack([p.dom_values for p in group]),
                                K.channel_error(first.ch.kind, first.ch.cm_per_unit),
                                reduction.tolerance(first.ch.kind), slopes=np.stack([p.prior for p in group]),
                                fixed_slopes=np.stack([p.fixed for p in group]))
        for i, plan in enumerate(group):
            plan.keep, plan.slopes, plan.error = reduced.keep[i], reduced.slopes[i], reduced.error[i]


def _emit_channel(writer, plan: _Plan, frames, enums, report) -> None:
    ch = plan.ch
    ia, ib = plan.ia, plan.ib
    has_left, has_right = plan.seams_l is not None, plan.seams_r is not None
    interior = plan.error[(1 if has_left else 0):len(plan.dom_frames) - (1 if has_right else 0)]
    err = float(interior.max(initial=0.0))
    if ch.kind == "location":
        report.max_error_cm = max(report.max_error_cm, err)
    elif ch.kind != "scalar":
        report.max_error_deg = max(report.max_error_deg, err)
    report.channels_keyed.append(f"{ch.bone}.{ch.prop}")
    C = plan.dom_values.shape[1]
    report.range_keys_unreduced += C * (ib - ia + 1)
    for c in range(C):
        keep = np.flatnonzero(plan.keep[:, c])
        kf, kv, km = plan.dom_frames[keep], plan.dom_values[keep, c:c + 1], plan.slopes[keep, c:c + 1]
        left, right = K.bezier_handles(kf, kv, km)
        kv, left, right = kv[:, 0], left[:, 0], right[:, 0]
        in_range = (kf >= frames[ia] - _EPS) & (kf <= frames[ib] + _EPS)
        report.range_keys += int(in_range.sum())
        inner = slice(1 if has_left else 0, len(keep) - (1 if has_right else 0))
        parts = []
        if has_left:
            s = plan.seams_l[c]
            parts += [s.kept, s.extra, _boundary_key(s, right[0], "left", enums)]
        parts.append(_new_keys(kf[inner], kv[inner], left[inner], right[inner], enums))
        if has_right:
            s = plan.seams_r[c]
            parts += [_boundary_key(s, left[-1], "right", enums), s.extra, s.kept]
        keys = _Keys.concat(parts)
        fc = writer.new(ch.data_path, c, ch.group or ch.bone)
        if plan.curves[c] is not None:     # settings first: their updates recompute handles (see copy_fcurve)
            copy_curve_settings(plan.curves[c], fc)
            fc.mute = False
        keys.write(fc)                     # no fc.update(): sorted keys whose handles are all set
        report.curves += 1
        report.keys += len(keys)
