"""Tracking an image sequence into a results file, resumably: the engine of ``hpjax track``.

:class:`TrackingRun` reads the frames of one or more sources (folders, multi-page TIFFs, image
files; :func:`hpjax.io.iter_frames` with ``errors="keep"``), measures the first frame that holds
a code with the full :func:`hpjax.detect`, and every later frame with :meth:`Tracker.update`
(one compiled step per frame; a lost code is re-detected on that frame). It writes one row per
frame and tracked marker (:data:`COLUMNS`) and flushes the file after every frame.

Resuming
--------
After each frame a small checkpoint ``<out>.resume.json`` is replaced atomically: the last
complete frame, the byte size of the results file at that point, the run's settings and the
tracker's full state. ``resume=True`` truncates the results file to that size (dropping a
partly written frame), restores the tracker exactly and goes on with the next frame, so the
final file is byte-for-byte the one an uninterrupted run writes. Without a usable checkpoint it
drops the rows of the last frame in the file (it may be incomplete) and re-seeds by detecting on
that frame.

Rows whose frame could not be measured carry a status instead of a pose: ``unreadable`` (the
image could not be decoded; the reason is in ``note``), ``bad-frame`` (wrong shape), ``no-code``
(no code measured yet: the tracker is seeded by the first frame that has one), or a tracking
status of :data:`hpjax.TRACK_STATUS_NAMES` (``jump``, ``out-of-frame``, ``signal-lost``, …) for a
marker that was lost and not found again by re-detection. One bad frame never stops the run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hpjax import Marker, Pose, Tracker, TrackState, detect, relative_pose
from hpjax.io import (
    Frame,
    ImageReadError,
    count_frames,
    encode_rows,
    iter_frames,
    parse_table,
    table_header,
)
from hpjax.track import EMPTY, TRACK_OK, TRACK_STATUS_NAMES

__all__ = ["COLUMNS", "FORMATS", "TrackingRun", "checkpoint_path", "holds_no_frame",
           "read_rows"]

COLUMNS = ("frame", "file", "id", "x", "y", "theta", "pixel_size", "x_phys", "y_phys", "status",
           "peak_power", "residual_rms", "jump", "detected", "ref_id", "rel_u", "rel_v",
           "rel_theta", "note")
"""Columns of a tracking results file, in order.

frame (from 0), file (``stack.tif#3`` for a TIFF page), id, x, y (px), theta (rad), pixel_size
(µm/px: the unit of the period per px), x_phys, y_phys (µm: x · pixel_size), status ("ok" when
measured), peak_power (fraction of the snapshot's AC spectral energy in the lattice peaks),
residual_rms (rad, plane-fit residual), jump (px moved since the last good pose), detected (1
where the full detector seeded the marker in this frame), ref_id and rel_u, rel_v (µm), rel_theta
(rad): the pose of this code in the axes of the reference code, note (why a frame failed). Pose
and relative-pose cells are empty when not measured.
"""

FORMATS = ("csv", "jsonl")
_INT_COLUMNS = ("frame", "id", "detected", "ref_id")
_STR_COLUMNS = ("file", "status", "note")
_TYPES = {c: int if c in _INT_COLUMNS else str if c in _STR_COLUMNS else float for c in COLUMNS}
_CHECKPOINT_VERSION = 1
# settings that must agree between a run and its resumption
_SETTINGS = ("period", "n_modules", "polarity", "bits", "format", "snapshot", "sources")


def checkpoint_path(out: str | os.PathLike) -> Path:
    """Path of the resume checkpoint of results file ``out``: ``<out>.resume.json``."""
    out = Path(out)
    return out.with_name(out.name + ".resume.json")


def _frame_key(name: str) -> str:
    """A frame's file name without its folder (``f003.tif``, ``stack.tif#3``), for matching."""
    return Path(name).name


# -- rows ------------------------------------------------------------------------------------


def _encode(rows: Sequence[dict], fmt: str) -> bytes:
    return encode_rows(rows, COLUMNS, fmt, _TYPES)


def _header(fmt: str) -> bytes:
    return table_header(COLUMNS, fmt)


def _parse_lines(data: bytes, fmt: str) -> list[tuple[int, dict]]:
    """(end byte offset, row) of every complete (newline-terminated) row of a results file.

    ``ValueError`` when the file is not an hpjax tracking file.
    """
    try:
        rows = parse_table(data, fmt, COLUMNS, _TYPES)[1]
    except ValueError as err:
        if fmt == "csv" and "header" in str(err):
            raise ValueError("its first line is not the header of an hpjax track CSV") from None
        raise
    for _, row in rows:
        if not isinstance(row.get("frame"), int):
            raise ValueError(f"a row without a frame number: {row}")
    return rows


def read_rows(path: str | os.PathLike, fmt: str | None = None) -> list[dict]:
    """The rows of a tracking results file (CSV or JSON lines), as dicts with typed values.

    Integer columns are ints, numeric columns floats, empty cells None. A partly written last
    line is ignored. ``fmt``: "csv" or "jsonl"; None: from the extension (``.jsonl`` or CSV).
    """
    p = Path(path)
    fmt = fmt or ("jsonl" if p.suffix.lower() in (".jsonl", ".ndjson") else "csv")
    try:
        return [row for _, row in _parse_lines(p.read_bytes(), fmt)]
    except ValueError as err:
        raise ValueError(f"cannot read tracking results '{p}': {err}") from None


def holds_no_frame(path: str | os.PathLike, fmt: str) -> bool:
    """True when ``path`` is a tracking file without a single complete row (a run stopped
    during its first frame): starting again loses nothing."""
    try:
        data = Path(path).read_bytes()
        return not _parse_lines(data, fmt) and (not data or data.startswith(_header(fmt)))
    except (OSError, ValueError):
        return False


# -- tracker state ---------------------------------------------------------------------------


def _nan_to_none(values) -> list:
    return [float(v) if math.isfinite(float(v)) else None for v in np.asarray(values).ravel()]


def _none_to_nan(values) -> list[float]:
    return [math.nan if v is None else float(v) for v in values]


def _tracker_to_json(tracker: Tracker) -> dict:
    st, spec = tracker.state, tracker.spec
    return {
        "frame_shape": list(spec.frame_shape),
        "snapshot": spec.snapshot,
        "n_modules": spec.n_modules,
        "dtype": spec.dtype,
        "period": tracker.period,
        "state": {
            "x": _nan_to_none(st.pose.x), "y": _nan_to_none(st.pose.y),
            "theta": _nan_to_none(st.pose.theta),
            "pixel_period": _nan_to_none(st.pixel_period), "sign": _nan_to_none(st.sign),
            "marker_id": [int(v) for v in np.asarray(st.marker_id)],
            "status": [int(v) for v in np.asarray(st.status)],
            "ref_power": _nan_to_none(st.ref_power), "frame": int(st.frame),
        },
    }


def _tracker_from_json(d: dict) -> Tracker:
    """The tracker of a checkpoint, with exactly its state (same spec: no recompilation)."""
    s = d["state"]
    period = float(d["period"])
    n = len(s["marker_id"])
    pp = _none_to_nan(s["pixel_period"])
    fill = float(np.nanmedian(pp)) if np.isfinite(pp).any() else 8.0
    shape = tuple(int(v) for v in d["frame_shape"])
    # placeholder markers give the spec; the state is then replaced by the saved one
    markers = [Marker(id=max(int(s["marker_id"][i]), 0), pose=Pose(0.0, 0.0, 0.0),
                      pixel_size=period / (pp[i] if math.isfinite(pp[i]) else fill),
                      n_modules=int(d["n_modules"]), polarity="bright", period=period)
               for i in range(n)]
    tracker = Tracker(markers, shape, n_modules=int(d["n_modules"]), snapshot=int(d["snapshot"]),
                      max_markers=n, dtype=d["dtype"])
    dt = jnp.dtype(d["dtype"])
    tracker.state = TrackState(
        pose=Pose(jnp.asarray(_none_to_nan(s["x"]), dt), jnp.asarray(_none_to_nan(s["y"]), dt),
                  jnp.asarray(_none_to_nan(s["theta"]), dt)),
        pixel_period=jnp.asarray(pp, dt),
        sign=jnp.asarray(_none_to_nan(s["sign"]), dt),
        marker_id=jnp.asarray(s["marker_id"], jnp.int32),
        status=jnp.asarray(s["status"], jnp.int32),
        ref_power=jnp.asarray(_none_to_nan(s["ref_power"]), dt),
        period=jnp.asarray(period, dt),
        frame=jnp.asarray(int(s["frame"]), jnp.int32),
    )
    return tracker


# -- the run ---------------------------------------------------------------------------------


@dataclasses.dataclass
class RunReport:
    """What :meth:`TrackingRun.run` did: frames ``first_frame … last_frame`` in ``elapsed`` s."""

    first_frame: int
    last_frame: int
    n_frames: int
    rows: int
    elapsed: float
    resumed: bool
    notes: list[str]

    @property
    def frames_done(self) -> int:
        return self.last_frame - self.first_frame + 1

    @property
    def fps(self) -> float:
        return self.frames_done / self.elapsed if self.elapsed > 0 else 0.0


class TrackingRun:
    """One tracking run of image sources into a results file (see the module docstring).

    Parameters
    ----------
    sources : folders, multi-page TIFFs, image files or glob patterns, tracked in order as one
        sequence.
    period : the codes' dot period λ (physical units, µm): pixel size = λ / pixel period.
    out : results file (CSV, or JSON lines with ``fmt="jsonl"``).
    fmt : "csv" or "jsonl".
    reference : ID of the reference code of the relative poses; None: the smallest ID tracked.
    n_modules, polarity : restrict the detection (as in :func:`hpjax.detect`).
    bits : data bits of integer images (12 for 12-bit data stored in 16 bits).
    snapshot : snapshot size S (px) of detection and tracking; None: detect's choice.
    resume : continue the run recorded in ``out`` (and its checkpoint) instead of starting one.

    ``ValueError`` (an :class:`~hpjax.io.ImageReadError` for the sources) at construction for
    anything wrong with the input: missing source, empty folder, settings that differ from
    those of the run being resumed, a results file that is not a tracking file.
    """

    def __init__(self, sources: Sequence[str | os.PathLike], period: float, out: str | os.PathLike,
                 *, fmt: str = "csv", reference: int | None = None, n_modules: int | None = None,
                 polarity: str | None = None, bits: int | None = None,
                 snapshot: int | None = None, resume: bool = False):
        if fmt not in FORMATS:
            raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive number (physical units), got {period!r}")
        self.sources = [str(s) for s in sources]
        if not self.sources:
            raise ValueError("no image source given")
        self.out = Path(out)
        self.checkpoint = checkpoint_path(self.out)
        self.settings = {"period": float(period), "n_modules": n_modules, "polarity": polarity,
                         "bits": bits, "format": fmt, "snapshot": snapshot,
                         "sources": [_frame_key(s.rstrip("/\\")) or s for s in self.sources]}
        self.fmt = fmt
        self.reference = reference
        # frames per source (an unreadable file counts as one frame); raises for a bad source
        self.counts = [count_frames(s, errors="keep") for s in self.sources]
        self.n_frames = sum(self.counts)
        self.tracker: Tracker | None = None
        self.start = 0
        self.truncate_to = 0
        self.resumed = False
        self.notes: list[str] = []
        self.last_frame = -1
        self.rows_written = 0
        self.rows: list[dict] = []  # every row of the results file, as written
        if resume and self.out.exists():
            self._prepare_resume()
        elif resume:
            self.notes.append(f"nothing to resume ('{self.out}' does not exist): starting a "
                              "new run")

    # -- resume ----------------------------------------------------------------------------

    def _load_checkpoint(self) -> dict | None:
        try:
            ck = json.loads(self.checkpoint.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(ck, dict) or ck.get("version") != _CHECKPOINT_VERSION:
            return None
        return ck

    def _prepare_resume(self) -> None:
        data = self.out.read_bytes()
        try:
            lines = _parse_lines(data, self.fmt)
        except ValueError as err:
            raise ValueError(f"cannot resume from '{self.out}': {err} (is it a tracking file "
                             f"in {self.fmt} format?)") from None
        ck = self._load_checkpoint()
        if ck is not None:
            saved = ck.get("settings", {})
            for key in _SETTINGS:
                given, was = self.settings[key], saved.get(key)
                if key in ("n_modules", "polarity", "bits", "snapshot") and given is None:
                    self.settings[key] = was  # not given again: take the run's setting
                elif given != was:
                    raise ValueError(f"cannot resume '{self.out}': it was started with {key} "
                                     f"{was!r}, not {given!r} (start a new run with --overwrite)")
            if self.reference is None:
                self.reference = ck.get("reference")
            elif ck.get("reference") is not None and self.reference != ck["reference"]:
                raise ValueError(f"cannot resume '{self.out}': it was started with reference "
                                 f"ID {ck['reference']}, not {self.reference}")
        self.resumed = True
        size = int(ck.get("rows_bytes", -1)) if ck else -1
        ends = {end for end, _ in lines} | {len(_header(self.fmt))}
        if ck is not None and size in ends and size <= len(data):
            last = int(ck["frame"])
            rows = [r for end, r in lines if end <= size]
            if rows and (rows[-1]["frame"] != last):
                ck = None  # the file and the checkpoint disagree: fall back to the rows
            else:
                self.start, self.truncate_to = last + 1, size
                self.rows_written = len(rows)
                self.rows = rows
                self._check_source(rows)
                if ck.get("tracker") is not None:
                    self.tracker = _tracker_from_json(ck["tracker"])
                if len(data) > size:
                    self.notes.append(f"dropped {len(data) - size} bytes of a partly written "
                                      f"frame {last + 1}")
                return
        # no usable checkpoint: drop the last frame present (maybe partial), re-detect there
        if not lines:
            self.start, self.truncate_to = 0, 0
            self.notes.append("no complete row to resume from: starting again")
            return
        last = lines[-1][1]["frame"]
        keep = [(end, r) for end, r in lines if r["frame"] < last]
        self.start = last
        self.truncate_to = keep[-1][0] if keep else len(_header(self.fmt))
        self.rows_written = len(keep)
        self.rows = [r for _, r in keep]
        self._check_source([r for _, r in keep])
        self.notes.append(f"no checkpoint ({self.checkpoint.name}): re-detecting the codes at "
                          f"frame {last}")

    def _check_source(self, rows: list[dict]) -> None:
        """ValueError when the rows' last frame is not the same file in the current source."""
        if not rows:
            return
        frame, name = rows[-1]["frame"], rows[-1]["file"]
        if frame >= self.n_frames:
            raise ValueError(f"cannot resume '{self.out}': it holds frame {frame} but the source "
                             f"has {self.n_frames} frames")
        for fr in self._frames(frame):
            if _frame_key(fr.file) != _frame_key(name):
                raise ValueError(f"cannot resume '{self.out}': its frame {frame} is '{name}' but "
                                 f"the source's frame {frame} is '{fr.file}'")
            break

    # -- frames ----------------------------------------------------------------------------

    def _frames(self, start: int) -> Iterator[Frame]:
        """Frames ``start …`` of the concatenated sources, globally numbered."""
        offset = 0
        for source, n in zip(self.sources, self.counts, strict=True):
            if start < offset + n:
                for fr in iter_frames(source, bits=self.settings["bits"],
                                      start=max(0, start - offset), errors="keep"):
                    yield dataclasses.replace(fr, index=fr.index + offset)
            offset += n

    def _seed(self, frame: Frame) -> list[dict] | None:
        """Detect on a frame; on success set the tracker and return the rows, else None."""
        s = self.settings
        markers = detect(frame.image, period=s["period"], n_modules=s["n_modules"],
                         polarity=s["polarity"], snapshot=s["snapshot"])
        ok = [m for m in markers if m.ok]
        if not ok:
            return None
        sizes = [m.n_modules for m in ok]
        n_modules = s["n_modules"]
        if n_modules is None:  # the reference's N, else the most common one
            ref = [m for m in ok if m.id == self.reference]
            n_modules = ref[0].n_modules if ref else max(set(sizes), key=sizes.count)
        ok = [m for m in ok if m.n_modules == n_modules]
        ids = sorted({m.id for m in ok})
        if self.reference is None:
            self.reference = ids[0]
        elif self.reference not in ids:
            raise _UserInputError(
                f"reference ID {self.reference} is not among the codes found in frame "
                f"{frame.index} ('{frame.file}': IDs {', '.join(map(str, ids))})")
        self.tracker = Tracker(ok, frame.image.shape, n_modules=n_modules,
                               snapshot=s["snapshot"])
        slots = [dict(id=m.id, ok=True, x=float(m.pose.x), y=float(m.pose.y),
                      theta=float(m.pose.theta), pixel_size=float(m.pixel_size),
                      peak_power=m.quality.get("peak_power"),
                      residual_rms=m.quality.get("residual_rms"), jump=None, detected=1,
                      status="ok") for m in ok[: self.tracker.spec.n_markers]]
        return self._rows(frame, slots)

    def _track(self, frame: Frame) -> list[dict]:
        tracker = self.tracker
        res = tracker.update(frame.image)
        ids = tracker.marker_ids
        a = {k: np.asarray(v) for k, v in (
            ("x", res.pose.x), ("y", res.pose.y), ("theta", res.pose.theta),
            ("pixel_size", res.pixel_size), ("status", res.status),
            ("peak_power", res.peak_power), ("residual_rms", res.residual_rms),
            ("jump", res.jump), ("reseeded", res.reseeded))}
        slots = []
        for i, marker_id in enumerate(ids):
            status = int(a["status"][i])
            if status == EMPTY or marker_id < 0:
                continue
            ok = status == TRACK_OK
            slots.append(dict(
                id=marker_id, ok=ok, status=TRACK_STATUS_NAMES.get(status, str(status)),
                x=float(a["x"][i]), y=float(a["y"][i]), theta=float(a["theta"][i]),
                pixel_size=float(a["pixel_size"][i]), peak_power=float(a["peak_power"][i]),
                residual_rms=float(a["residual_rms"][i]), jump=float(a["jump"][i]),
                detected=int(bool(a["reseeded"][i]))))
        return self._rows(frame, slots)

    def _rows(self, frame: Frame, slots: list[dict]) -> list[dict]:
        ref = next((s for s in slots if s["id"] == self.reference and s["ok"]), None)
        rows = []
        for s in slots:
            row = {"frame": frame.index, "file": frame.file, "id": s["id"], "status": s["status"],
                   "peak_power": s["peak_power"], "residual_rms": s["residual_rms"],
                   "jump": s["jump"], "detected": s["detected"]}
            if s["ok"]:
                ps = s["pixel_size"]
                row.update(x=s["x"], y=s["y"], theta=s["theta"], pixel_size=ps,
                           x_phys=s["x"] * ps, y_phys=s["y"] * ps)
                if ref is not None and s is not ref:
                    period = self.settings["period"]
                    rel = relative_pose(_as_marker(ref, period), _as_marker(s, period))
                    row.update(ref_id=self.reference, rel_u=float(rel.x), rel_v=float(rel.y),
                               rel_theta=float(rel.theta))
            rows.append(row)
        return rows

    def _measure(self, frame: Frame) -> list[dict]:
        """The rows of one frame; never raises for the frame's content."""
        bad = {"frame": frame.index, "file": frame.file}
        if frame.image is None:
            return [{**bad, "status": "unreadable", "note": frame.error}]
        if frame.image.ndim != 2:
            return [{**bad, "status": "bad-frame",
                     "note": f"not a gray image (shape {frame.image.shape})"}]
        if self.tracker is None:
            rows = self._seed(frame)
            if rows is None:
                return [{**bad, "status": "no-code",
                         "note": f"no HP code measured with period {self.settings['period']:g}"}]
            return rows
        shape = self.tracker.spec.frame_shape
        if frame.image.shape != shape:
            return [{**bad, "status": "bad-frame", "note": f"shape {frame.image.shape} differs "
                     f"from the first frame's {shape}"}]
        try:
            return self._track(frame)
        except ImageReadError as err:
            return [{**bad, "status": "unreadable", "note": str(err)}]
        except ValueError as err:  # a frame the tracker refuses (dtype, …)
            return [{**bad, "status": "bad-frame", "note": " ".join(str(err).split())}]

    def _write_checkpoint(self, frame: int, rows_bytes: int) -> None:
        ck = {"version": _CHECKPOINT_VERSION, "frame": frame, "rows_bytes": rows_bytes,
              "results": self.out.name, "settings": self.settings, "reference": self.reference,
              "tracker": None if self.tracker is None else _tracker_to_json(self.tracker)}
        tmp = self.checkpoint.with_name(self.checkpoint.name + ".tmp")
        tmp.write_text(json.dumps(ck, allow_nan=False), encoding="utf-8")
        os.replace(tmp, self.checkpoint)

    def _open_results(self):
        """The results file opened for this run, its header written and a checkpoint of it.

        A new run replaces an existing file only once it is known to be writable, and the old
        checkpoint only after the new header is on disk: a failure leaves both as they were.
        """
        if self.resumed:
            f = open(self.out, "r+b")
            f.truncate(self.truncate_to)
            f.seek(self.truncate_to)
            return f
        f = open(self.out, "ab")  # fails here, touching nothing, when it cannot be written
        try:
            f.truncate(0)
            f.write(_header(self.fmt))
            f.flush()
            self._write_checkpoint(-1, f.tell())
        except BaseException:
            f.close()
            raise
        return f

    def run(self, progress: bool = True,
            on_frame: Callable[[int], None] | None = None) -> RunReport:
        """Track the remaining frames, appending rows; returns a :class:`RunReport`.

        Parameters
        ----------
        progress : show a progress bar (tqdm) with frames/s on stderr.
        on_frame : called with the frame index after each frame's rows and checkpoint are
            written (a hook for tests and callers; an exception there stops the run, keeping
            every finished frame).
        """
        from tqdm import tqdm

        t0 = time.perf_counter()
        first = self.start
        with self._open_results() as f, tqdm(total=self.n_frames - first, desc="track",
                                             unit="frame", disable=not progress) as bar:
            for frame in self._frames(first):
                rows = self._measure(frame)
                f.write(_encode(rows, self.fmt))
                f.flush()
                self.rows.extend(rows)
                self.rows_written += len(rows)
                self.last_frame = frame.index
                self._write_checkpoint(frame.index, f.tell())
                bar.update(1)
                if on_frame is not None:
                    on_frame(frame.index)
        self.last_frame = max(self.last_frame, first - 1)
        return RunReport(first, self.last_frame, self.n_frames, self.rows_written,
                         time.perf_counter() - t0, self.resumed, self.notes)


class _UserInputError(ValueError):
    """A problem with the user's input found during the run (e.g. an absent reference ID)."""


def _as_marker(slot: dict, period: float) -> Marker:
    return Marker(id=slot["id"], pose=Pose(slot["x"], slot["y"], slot["theta"]),
                  pixel_size=slot["pixel_size"], n_modules=33, polarity="bright", period=period)
