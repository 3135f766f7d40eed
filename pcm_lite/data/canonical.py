"""Canonicalisation: every ScenarioNet converter variant -> one :class:`pcm_lite.data.scenario.Scenario`.

Real files differ by converter generation: ``valid`` as bool or
as float 0/1, sizes as ``(T,)``, ``(T, 1)`` or one ``size`` array ``(T, 3)``, heading ``(T, 1)``,
polylines ``(N, 2)`` or ``(N, 3)`` or Python lists, ids as int or str, nuScenes raw categories
(``vehicle.car``) and a nuScenes ego whose length and width are swapped, ``CROSS_WALK`` spelled the old
way, and a legacy top level without ``metadata``.
:func:`canonicalize` maps all of them onto one form and checks shapes on the way, so that
:mod:`pcm_lite.data.features` never needs to know which converter wrote a file.

Decisions (the format leaves them open):

* Values at invalid steps are garbage in real files; non-finite ones there are set to 0 (so masked arithmetic
  cannot turn into NaN). A non-finite value at a *valid* step raises :class:`ScenarioFormatError`.
* So does a physically implausible one (the bounds of :class:`pcm_lite.data.limits.ReadLimits`: a position
  far from the scene's reference, an absurd speed, a length or width outside (0, 30] m), with ``reason``
  ``implausible_value``: a finite 1e30 would otherwise pass every NaN check and only surface in training as a
  non-finite loss. The scene's reference is the median of the tracks' first valid positions (robust to a few
  bad tracks); a map feature with a point beyond ``max_position_offset`` of it is skipped and counted.
* Polygons (crosswalks, driveways, speed bumps, nuScenes sidewalks) are closed into a polyline
  (first point repeated at the end) with ``is_polygon=True``. Lanes that carry both a centre ``polyline`` and
  a ``polygon`` (nuScenes) keep the centre line.
* Point features (``STOP_SIGN`` with a ``position``) are **kept** as a one-point feature. Features with no
  geometry at all, with an empty one, or with a non-string ``type`` (a legacy quirk) are **skipped and
  counted** in ``scenario.metadata["pcm_lite_counts"]``, next to the fixes applied (e.g. the swapped
  nuScenes ego size).
* Every other problem of a file is a :class:`ScenarioFormatError` naming the file and the key path reached
  (``tracks/12/state/position``), whatever went wrong: a wrong type anywhere (an int ``ts``, a string
  ``current_time_index``, a list where a dict belongs) never escapes as a bare ``TypeError``. A scenario with
  more agents or map features than :class:`pcm_lite.data.limits.ReadLimits` allows is refused with
  ``reason`` ``too_many_agents`` / ``too_many_map_features``, and an id or name longer than
  ``ReadLimits.max_string_chars`` (each sample's meta copies it) with ``too_long_string``. Running out of
  memory is no property of the file: it raises ``reason`` ``out_of_memory``, which a dataset never caches.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from pcm_lite.data.limits import DEFAULT_LIMITS, ReadLimits
from pcm_lite.data.scenario import AGENT_TYPES, MapFeature, Scenario, Track

#: nuScenes raw categories (``track["metadata"]["type"]``) -> agent type, first matching prefix wins.
NUSCENES_CATEGORIES: tuple[tuple[str, str], ...] = (
    ("vehicle.bicycle", "CYCLIST"),
    ("vehicle.motorcycle", "CYCLIST"),
    ("vehicle.", "VEHICLE"),
    ("human.pedestrian", "PEDESTRIAN"),
)
#: Waymo's integer ``ObjectType`` codes, seen in some legacy files instead of strings.
WAYMO_TYPE_CODES: dict[int, str] = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}
#: Old spellings of map types -> the current ``MetaDriveType`` string.
MAP_TYPE_ALIASES: dict[str, str] = {"CROSS_WALK": "CROSSWALK"}


class ScenarioFormatError(ValueError):
    """A scenario file that does not have the ScenarioNet form (or that the reader refuses).

    The message names the file and the key path, e.g.
    ``sd_x.pkl: tracks/12/state/position: expected shape (91, 2|3), got (90, 3)``. Attributes: ``file`` and
    ``key`` (the key path, ``""`` when the problem is the file as a whole) where known, and ``reason``, the
    category a dataset counts it under (``unreadable_scenario`` unless set).
    """

    reason = "unreadable_scenario"

    def __init__(self, message: str = "", *, file: str = "", key: str = "", reason: str = "") -> None:
        """The message plus the optional structured parts (see the class docstring)."""
        super().__init__(message)
        self.file, self.key = file, key
        if reason:
            self.reason = reason


def short_repr(value: object, limit: int = 60) -> str:
    """A repr for error messages: containers by type and length, long reprs cut to ``limit`` characters."""
    if isinstance(value, (list, tuple, dict, set, frozenset, np.ndarray)):
        return f"{type(value).__name__} of {len(value)}"
    try:
        text = repr(value)
    except Exception:  # e.g. an int too long to print
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def agent_type(raw_type: object) -> str:
    """Map a file's object type (MetaDrive string, nuScenes category or Waymo code) to :data:`AGENT_TYPES`."""
    if isinstance(raw_type, (int, np.integer)) and not isinstance(raw_type, bool):
        return WAYMO_TYPE_CODES.get(int(raw_type), "OTHER")
    name = str(raw_type)
    upper = name.upper().removeprefix("TYPE_")  # Waymo proto names: TYPE_VEHICLE
    if upper in AGENT_TYPES:
        return upper
    for prefix, kind in NUSCENES_CATEGORIES:
        if name.lower().startswith(prefix):
            return kind
    return "OTHER"


class _Ctx:
    """Where we are (file, length T, the key path reached) plus the counts of what was skipped or fixed."""

    def __init__(self, source: str, length: int = 0) -> None:
        self.source, self.T, self.counts, self.where = source, length, Counter(), "top level"

    def error(self, key_path: str, problem: str, reason: str = "") -> ScenarioFormatError:
        return ScenarioFormatError(f"{self.source}: {key_path}: {problem}", file=self.source, key=key_path,
                                   reason=reason)


def _got(value: object) -> str:
    """``str 'ten'`` / ``list of 3``: what a wrong value is, for an error message."""
    if isinstance(value, (list, tuple, dict, set, frozenset, np.ndarray)):
        return short_repr(value)
    return f"{type(value).__name__} {short_repr(value)}"


def _int(value: object) -> int | None:
    """``value`` as an int if it is one (int, numpy integer or an integral float; not a bool), else None."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return int(value)
    return None


def _ids(value: object, ctx: _Ctx, key_path: str) -> list[str]:
    """A list of lane / track ids (list, tuple, set or array of str/int) -> list of str."""
    if value is None:
        return []
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple, set, frozenset)):
        raise ctx.error(key_path, f"expected a list of ids, got {_got(value)}")
    for x in value:
        if not isinstance(x, (str, int, np.integer)):
            raise ctx.error(key_path, f"expected ids (str or int), got {_got(x)}")
    return [str(x) for x in value]


def _numeric(value: object, ctx: _Ctx, key_path: str) -> np.ndarray:
    """``np.asarray(value, float64)`` (lists of lists/tuples included) or a clear error."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ctx.error(key_path, f"expected a numeric array, got {type(value).__name__} ({exc})") from None


def _half_width(value: object, ctx: _Ctx) -> float:
    """A lane's ``width`` (N, 2) [left, right half widths] -> half its width (m): the median over the points
    of the mean of left and right, ignoring values <= 0 or non-finite. 0.0 when absent or unusable (another
    shape is ambiguous: counted, not guessed)."""
    if value is None:
        return 0.0
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.ndim != 2 or a.shape[1] < 2:
        ctx.counts["ignored map feature width: not (N, 2) half widths"] += 1
        return 0.0
    hw = a[:, :2].mean(axis=1)  # (N,)
    hw = hw[np.isfinite(hw) & (hw > 0)]
    return float(np.median(hw)) if hw.size else 0.0


def _per_step(value: object, ctx: _Ctx, key_path: str, columns: int = 0) -> np.ndarray:
    """A per-step array: ``(T,)``/``(T, 1)`` -> ``(T,)``; with ``columns=2``: ``(T, >=2)`` -> ``(T, 2)``."""
    a, T = _numeric(value, ctx, key_path), ctx.T
    if columns == 0:
        if a.shape == (T, 1):
            return a[:, 0]  # (T, 1) -> (T,)
        if a.shape == (T,):
            return a
        raise ctx.error(key_path, f"expected shape ({T},) or ({T}, 1), got {a.shape}")
    if a.ndim == 2 and a.shape[0] == T and a.shape[1] >= columns:
        return a[:, :columns]  # (T, 3) -> (T, 2): drop z
    raise ctx.error(key_path, f"expected shape ({T}, 2|3), got {a.shape}")


def _finite_at_valid(a: np.ndarray, valid: np.ndarray, ctx: _Ctx, key_path: str) -> np.ndarray:
    """Raise on a non-finite value at a valid step; zero the non-finite garbage at invalid steps."""
    finite = np.isfinite(a).reshape(len(a), -1).all(axis=1)  # (T,)
    bad = ~finite & valid
    if bad.any():
        step = int(np.argmax(bad))
        raise ctx.error(key_path, f"non-finite value at valid step {step} (of {len(a)})")
    if not finite.all():
        a = a.copy()
        a[~finite] = 0.0
    return a


def _implausible(ctx: _Ctx, key_path: str, bad: np.ndarray, values: np.ndarray, what: str,
                 bound: str) -> ScenarioFormatError:
    """The ``implausible_value`` error at the first valid step where ``bad`` holds."""
    step = int(np.argmax(bad))
    return ctx.error(key_path, f"{what} {float(values[step]):.4g} at valid step {step} is implausible "
                               f"({bound})", reason="implausible_value")


def _text(value: object, ctx: _Ctx, key_path: str, limits: ReadLimits, what: str = "the text") -> str:
    """``str(value)``, refused (``too_long_string``, the text left out of the message) when it holds more than
    ``limits.max_string_chars`` characters: every sample's meta copies the ids and names of its file."""
    text = value if isinstance(value, str) else str(value)
    if len(text) > limits.max_string_chars:
        raise ctx.error(key_path, f"{what} has {len(text)} characters ({short_repr(text, 40)}), more than "
                                  f"ReadLimits.max_string_chars = {limits.max_string_chars}: refused",
                        reason="too_long_string")
    return text


def _check_motion(arrays: dict, valid: np.ndarray, ctx: _Ctx, where: str, size_key: str,
                  limits: ReadLimits) -> None:
    """Refuse a speed over ``limits.max_speed`` or a length / width outside (0, ``limits.max_size``] at a
    valid step (``implausible_value``); values at invalid steps are garbage and stay unchecked."""
    speed = np.where(valid, np.hypot(arrays["velocity"][:, 0], arrays["velocity"][:, 1]), 0.0)  # (T,)
    bad = speed > limits.max_speed
    if bad.any():
        raise _implausible(ctx, f"{where}/state/velocity", bad, speed, "speed (m/s)",
                           f"ReadLimits.max_speed = {limits.max_speed:g} m/s")
    for key in ("length", "width"):
        a = arrays[key]
        bad = valid & ~((a > 0) & (a <= limits.max_size))
        if bad.any():
            path = f"{where}/state/{key if size_key != 'size' else 'size'}"
            raise _implausible(ctx, path, bad, a, f"{key} (m)",
                               f"expected in (0, {limits.max_size:g}] m, ReadLimits.max_size")


def _track(tid: str, raw: object, ctx: _Ctx, dataset: str, sdc_id: str | None,
           limits: ReadLimits = DEFAULT_LIMITS) -> Track:
    """One ``tracks[tid]`` entry -> :class:`Track` (finite and plausible at its valid steps)."""
    where = f"tracks/{tid}"
    if not isinstance(raw, dict):
        raise ctx.error(where, f"expected a dict, got {type(raw).__name__}")
    state = raw.get("state")
    if not isinstance(state, dict):
        problem = "missing key" if state is None else f"expected a dict, got {type(state).__name__}"
        raise ctx.error(f"{where}/state", problem)
    for key in ("position", "heading", "velocity", "valid"):
        if key not in state:
            raise ctx.error(f"{where}/state/{key}", "missing key")
    valid = _per_step(state["valid"], ctx, f"{where}/state/valid") > 0.5  # bool or float 0/1 -> (T,) bool
    arrays = {
        "position": _per_step(state["position"], ctx, f"{where}/state/position", columns=2),
        "heading": _per_step(state["heading"], ctx, f"{where}/state/heading"),
        "velocity": _per_step(state["velocity"], ctx, f"{where}/state/velocity", columns=2),
    }
    size_key = "length"
    if "length" in state and "width" in state:
        arrays["length"] = _per_step(state["length"], ctx, f"{where}/state/length")
        arrays["width"] = _per_step(state["width"], ctx, f"{where}/state/width")
    elif "size" in state:  # 2023-03 MetaDrive files and legacy: one (T, 3) array [length, width, height]
        size_key = "size"
        size = _per_step(state["size"], ctx, f"{where}/state/size", columns=2)
        arrays["length"], arrays["width"] = size[:, 0], size[:, 1]
    else:
        raise ctx.error(f"{where}/state/length", "missing key (neither length/width nor size)")
    for key, a in arrays.items():
        arrays[key] = _finite_at_valid(a, valid, ctx, f"{where}/state/{key}")
    _check_motion(arrays, valid, ctx, where, size_key, limits)

    length, width = arrays["length"], arrays["width"]
    if dataset == "nuscenes" and tid == sdc_id and valid.any():
        if np.median(length[valid]) < np.median(width[valid]):  # every nuScenes converter swaps the ego's
            length, width = width, length
            ctx.counts["fixed: nuScenes ego length/width swapped"] += 1

    track_md = raw.get("metadata")
    if track_md is not None and not isinstance(track_md, dict):
        raise ctx.error(f"{where}/metadata", f"expected a dict, got {type(track_md).__name__}")
    raw_type = raw.get("type")
    if raw_type is None:
        raw_type = (track_md or {}).get("type", "OTHER")
    if not isinstance(raw_type, (str, int, np.integer)):
        raise ctx.error(f"{where}/type", f"expected a str, got {type(raw_type).__name__}")
    return Track(
        id=tid,
        type=agent_type(raw_type),
        position=arrays["position"],
        heading=arrays["heading"],
        velocity=arrays["velocity"],
        valid=valid,
        length=length,
        width=width,
        raw_type=str(raw_type),
    )


def _map_feature(fid: str, raw: object, ctx: _Ctx) -> MapFeature | None:
    """One ``map_features[fid]`` entry -> :class:`MapFeature`, or ``None`` (skipped and counted)."""
    where = f"map_features/{fid}"
    if not isinstance(raw, dict):
        raise ctx.error(where, f"expected a dict, got {type(raw).__name__}")
    ftype = raw.get("type")
    if not isinstance(ftype, str):
        ctx.counts["skipped map feature: type is not a string"] += 1
        return None
    ftype = ftype.upper()  # legacy files write e.g. "stop_sign"
    ftype = MAP_TYPE_ALIASES.get(ftype, ftype)

    is_polygon = False
    if raw.get("polyline") is not None:
        key, points = "polyline", raw["polyline"]
    elif raw.get("polygon") is not None:
        key, points, is_polygon = "polygon", raw["polygon"], True
    elif raw.get("position", raw.get("pos")) is not None:  # STOP_SIGN: one point
        key = "position" if "position" in raw else "pos"
        points = np.reshape(_numeric(raw[key], ctx, f"{where}/{key}"), (1, -1))  # (3,) -> (1, 3)
    else:
        ctx.counts[f"skipped map feature: no geometry ({ftype})"] += 1
        return None
    a = _numeric(points, ctx, f"{where}/{key}")
    if a.size == 0:
        ctx.counts[f"skipped map feature: empty {key} ({ftype})"] += 1
        return None
    if a.ndim != 2 or a.shape[1] < 2:
        raise ctx.error(f"{where}/{key}", f"expected shape (N, 2|3), got {a.shape}")
    finite = np.isfinite(a[:, :2]).all(axis=1)  # (N,)
    if not finite.all():
        raise ctx.error(f"{where}/{key}", f"non-finite value at point {int(np.argmax(~finite))}")
    xy = a[:, :2]  # (N, 2|3) -> (N, 2)
    if is_polygon and len(xy) > 2 and not np.array_equal(xy[0], xy[-1]):
        xy = np.concatenate([xy, xy[:1]], axis=0)  # close the ring: (N + 1, 2)
    return MapFeature(
        id=fid,
        type=ftype,
        points=np.ascontiguousarray(xy),
        is_polygon=is_polygon,
        entry_lanes=_ids(raw.get("entry_lanes", raw.get("entry")), ctx, f"{where}/entry_lanes"),
        exit_lanes=_ids(raw.get("exit_lanes", raw.get("exit")), ctx, f"{where}/exit_lanes"),
        half_width=_half_width(raw.get("width"), ctx),
    )


def scene_reference(tracks: dict[str, Track]) -> np.ndarray | None:
    """The scene's reference point (2,): the median of the tracks' first valid positions (None: no valid
    step). A median, so that a few bad tracks cannot move it away from the scene."""
    first = [tr.position[int(np.argmax(tr.valid))] for tr in tracks.values() if tr.valid.any()]
    return np.median(np.asarray(first, dtype=np.float64), axis=0) if first else None


def _check_positions(tracks: dict[str, Track], ref: np.ndarray, ctx: _Ctx, limits: ReadLimits) -> None:
    """Refuse a valid position beyond ``limits.max_position_offset`` of ``ref`` (``implausible_value``)."""
    for tid, tr in tracks.items():
        off = np.where(tr.valid, np.abs(tr.position - ref).max(axis=1), 0.0)  # (T,)
        bad = off > limits.max_position_offset
        if bad.any():
            raise _implausible(ctx, f"tracks/{tid}/state/position", bad, off,
                               "distance (m) from the scene's reference (the median of the tracks' first "
                               "valid positions)", f"ReadLimits.max_position_offset = "
                                                   f"{limits.max_position_offset:g} m")


def _plausible_scene(tracks: dict[str, Track], features: dict[str, MapFeature], ctx: _Ctx,
                     limits: ReadLimits) -> dict[str, MapFeature]:
    """Check the tracks' positions against the scene's reference and drop (and count) every map feature with
    a point beyond ``limits.max_position_offset`` of it; return the map features kept."""
    ref = scene_reference(tracks)
    key = "tracks"
    if ref is None and features:  # no valid track: the map's own median
        key = "map_features"
        ref = np.median(np.concatenate([f.points[:1] for f in features.values()]), axis=0)
    if ref is None:
        return features
    if np.abs(ref).max() > limits.max_coordinate:
        raise ctx.error(key, f"the scene lies {np.abs(ref).max():.4g} m from the origin: implausible "
                             f"(ReadLimits.max_coordinate = {limits.max_coordinate:g} m)",
                        reason="implausible_value")
    _check_positions(tracks, ref, ctx, limits)
    kept = {}
    for fid, f in features.items():
        if np.abs(f.points - ref).max() > limits.max_position_offset:
            ctx.counts["skipped map feature: farther than ReadLimits.max_position_offset from the scene"] += 1
        else:
            kept[fid] = f
    return kept


def _adapt_legacy(raw: dict) -> dict:
    """The early-2023 MetaDrive export without ``metadata`` (format doc section 8) -> the modern top level."""
    ts = raw.get("ts")
    metadata = {"dataset": "waymo", "legacy_version": raw.get("version", "")}
    if ts is not None:
        metadata["ts"] = ts
    if raw.get("sdc_track_index") is not None:
        metadata["sdc_id"] = raw["sdc_track_index"]  # legacy: a track *key*, int or str
    length = raw.get("length")
    if length is None and isinstance(ts, (list, tuple, np.ndarray)):
        length = len(ts)
    out = dict(raw, metadata=metadata, length=length)
    if not isinstance(out.get("dynamic_map_states"), dict):  # sometimes a [[{}]] list
        out["dynamic_map_states"] = {}
    return out


def _infer_length(raw: dict, md: dict, ctx: _Ctx, limits: ReadLimits) -> int:
    """T from ``length``, else ``metadata.track_length``, else ``len(ts)``, else the first track."""
    T, key = None, "length"
    for key, value in (("length", raw.get("length")), ("metadata/track_length", md.get("track_length"))):
        if value is not None:
            T = _int(value)
            if T is None:
                raise ctx.error(key, f"expected an int, got {_got(value)}")
            break
    else:
        key = "metadata/ts"
        if md.get("ts") is not None:
            T = len(_ts(md["ts"], ctx))
        else:
            for tid, tr in (raw.get("tracks") or {}).items():
                key = f"tracks/{tid}/state/position"
                try:
                    T = len(tr["state"]["position"])
                except (TypeError, KeyError):
                    pass
                break
    if T is None:
        raise ctx.error("length", "missing (and no metadata/ts or track to infer it from)")
    if not 1 <= T <= limits.max_steps:
        raise ctx.error(key, f"{T} steps: a scenario needs between 1 and {limits.max_steps} steps")
    return T


def _ts(ts: object, ctx: _Ctx) -> np.ndarray:
    """``metadata.ts`` as a 1-D float array, or a clear error."""
    if not isinstance(ts, (list, tuple, np.ndarray)):
        raise ctx.error("metadata/ts", f"expected a sequence of times, got {_got(ts)}")
    a = _numeric(ts, ctx, "metadata/ts")
    if a.ndim != 1:
        raise ctx.error("metadata/ts", f"expected shape (T,), got {a.shape}")
    return a


def _dt(md: dict, ctx: _Ctx) -> float:
    """Seconds per step from ``metadata.ts`` (median step, to 1 ms), else ``sample_rate``, else 0.1."""
    ts = md.get("ts")
    if ts is not None:
        a = _ts(ts, ctx)
        if len(a) >= 2:
            step = float(np.median(np.diff(a)))
            if np.isfinite(step) and step > 0:
                return round(step, 3)
    rate = md.get("sample_rate")
    if rate is None or rate == 0:
        return 0.1
    if not isinstance(rate, (int, float, np.integer, np.floating)) or isinstance(rate, bool) \
            or not 0 < float(rate) < 1e6:
        raise ctx.error("metadata/sample_rate", f"expected seconds per step, got {short_repr(rate)}")
    return float(rate)


def _target_ids(ttp: object, tracks: dict, ctx: _Ctx) -> list[str]:
    """``metadata.tracks_to_predict`` (dict id -> info, or a list) -> list of track ids (str)."""
    if ttp is None or (isinstance(ttp, (dict, list, tuple)) and not ttp):
        return []
    if isinstance(ttp, dict):
        items = ttp.items()
    elif isinstance(ttp, (list, tuple)):
        items = ((x, x) for x in ttp)
    else:
        raise ctx.error("metadata/tracks_to_predict",
                        f"expected a dict or a list of track ids, got {_got(ttp)}")
    ids = []
    for key, info in items:
        where = f"metadata/tracks_to_predict/{key[:60] if isinstance(key, str) else short_repr(key, 30)}"
        tid = info["track_id"] if isinstance(info, dict) and "track_id" in info else key
        if not isinstance(tid, (str, int, np.integer)) or isinstance(tid, bool):
            raise ctx.error(where, f"expected a track id, got {_got(tid)}")
        tid = str(tid)
        if tid not in tracks:
            raise ctx.error(where, f"{short_repr(tid)} is not a track")
        ids.append(tid)
    return ids


def canonicalize(raw: dict, source: str = "", *, limits: ReadLimits | None = None) -> Scenario:
    """Turn a raw scenario dict (any converter variant) into the canonical :class:`Scenario`.

    ``source`` (the file name) is used in error messages and stored in ``Scenario.source``; ``limits``
    (default :data:`pcm_lite.data.limits.DEFAULT_LIMITS`) caps the agents, map features and steps.
    Raises :class:`ScenarioFormatError` naming the file and the key path for missing keys, wrong types and
    shapes, non-finite values at valid steps and anything else that goes wrong on the way.
    """
    src = source or (f"scenario {short_repr(raw.get('id'))}" if isinstance(raw, dict) else "scenario")
    ctx = _Ctx(src)
    try:
        return _canonicalize(raw, source, ctx, limits or DEFAULT_LIMITS)
    except ScenarioFormatError:
        raise
    except MemoryError:  # not the file's fault: a dataset counts it for this run only, never caches it
        raise ctx.error(ctx.where, "out of memory while canonicalising", reason="out_of_memory") from None
    except Exception as exc:  # one bad file: whatever broke, name the file and the key path reached
        text = str(exc)
        text = text if len(text) <= 200 else text[:197] + "..."
        raise ctx.error(ctx.where, f"{type(exc).__name__}: {text}") from None


def _canonicalize(raw: dict, source: str, ctx: _Ctx, limits: ReadLimits) -> Scenario:
    """:func:`canonicalize` without the catch-all (``ctx.where`` follows the key path)."""
    if not isinstance(raw, dict):
        raise ctx.error("top level", f"expected a dict, got {type(raw).__name__}")
    legacy = "metadata" not in raw
    if legacy:
        raw = _adapt_legacy(raw)
    md = raw["metadata"]
    if not isinstance(md, dict):
        raise ctx.error("metadata", f"expected a dict, got {type(md).__name__}")
    for key, cap, reason in (("tracks", limits.max_agents, "too_many_agents"),
                             ("map_features", limits.max_map_features, "too_many_map_features")):
        if not isinstance(raw.get(key), dict):
            problem = "missing key" if key not in raw else f"expected a dict, got {type(raw[key]).__name__}"
            raise ctx.error(key, problem)
        if len(raw[key]) > cap:
            what = "agents" if key == "tracks" else "map features"
            raise ctx.error(key, f"{len(raw[key])} {what}, more than the cap of {cap} "
                                 f"(ReadLimits.max_{key if key == 'map_features' else 'agents'}): refused",
                            reason=reason)
    sid = raw.get("id", md.get("id", md.get("scenario_id")))
    if sid is None:
        raise ctx.error("id", "missing key")
    if not isinstance(sid, (str, int, np.integer)) or isinstance(sid, bool):
        raise ctx.error("id", f"expected a str, got {_got(sid)}")
    sid = _text(sid, ctx, "id", limits, "the scenario id")

    ctx.where = "length"
    ctx.T = _infer_length(raw, md, ctx, limits)
    if legacy:
        ctx.counts["fixed: legacy top level without metadata adapted"] += 1
    dataset = _text(md.get("dataset", ""), ctx, "metadata/dataset", limits, "the dataset name")
    city = _text(md.get("city") or md.get("map") or "", ctx, "metadata/city", limits, "the city name")
    sdc = md.get("sdc_id")
    if sdc is not None and (not isinstance(sdc, (str, int, np.integer)) or isinstance(sdc, bool)):
        raise ctx.error("metadata/sdc_id", f"expected a track id, got {_got(sdc)}")
    sdc_id = None if sdc is None else str(sdc)

    tracks: dict[str, Track] = {}
    for key, tr in raw["tracks"].items():
        tid = _text(key, ctx, "tracks", limits, "a track id")  # legacy files use int keys
        ctx.where = f"tracks/{tid}"
        if tid in tracks:
            raise ctx.error(f"tracks/{tid}", "duplicate track id (int and str keys collide)")
        tracks[tid] = _track(tid, tr, ctx, dataset, sdc_id, limits)
    if sdc_id is not None and sdc_id not in tracks:
        raise ctx.error("metadata/sdc_id", f"{short_repr(sdc_id)} is not a track")

    map_features: dict[str, MapFeature] = {}
    for key, feat in raw["map_features"].items():
        ctx.where = f"map_features/{_text(key, ctx, 'map_features', limits, 'a map feature id')}"
        mf = _map_feature(str(key), feat, ctx)
        if mf is not None:
            map_features[mf.id] = mf
    ctx.where = "tracks"
    map_features = _plausible_scene(tracks, map_features, ctx, limits)

    ctx.where = "metadata/current_time_index"
    cti = md.get("current_time_index")
    if cti is not None:
        index = _int(cti)
        if index is None:
            raise ctx.error("metadata/current_time_index",
                            f"expected an int, got {_got(cti)}")
        if not 0 <= index < ctx.T:
            raise ctx.error("metadata/current_time_index", f"{cti} is outside [0, {ctx.T})")
        cti = index
    ctx.where = "metadata/ts"
    dt = _dt(md, ctx)
    ctx.where = "metadata/tracks_to_predict"
    targets = _target_ids(md.get("tracks_to_predict"), tracks, ctx)
    ctx.where = "metadata"
    metadata = dict(md, pcm_lite_counts=dict(ctx.counts))
    return Scenario(
        id=sid,
        dataset=dataset,
        length=ctx.T,
        tracks=tracks,
        map_features=map_features,
        dt=dt,
        current_time_index=cti,
        sdc_id=sdc_id,
        tracks_to_predict=targets,
        city=city,
        source=source,
        metadata=metadata,
    )
