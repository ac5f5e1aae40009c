"""Reading microscope images and writing results.

Images
------
PNG, JPEG and BMP are read with Pillow (under scikit-image/imageio), TIFF with tifffile
(uncompressed, deflate, LZMA; LZW through imagecodecs when installed, else through Pillow's
libtiff). The format is recognised from the file's first bytes, not its extension.

- The native dtype is kept: uint8, uint16 (12-bit sensors are stored in 16 bits), float32/64.
- ``gray=True`` (default) turns RGB/RGBA into luminance, ``0.2126 R + 0.7152 G + 0.0722 B``
  (ITU-R BT.709, on the stored values, alpha dropped), returned as **float64 in the input's DN
  scale** (an 8-bit RGB image gives gray values in [0, 255]); gray+alpha keeps the gray channel in
  its native dtype. A converted image is float, so ask :func:`full_scale` with the source's
  ``bits`` (or dtype) for its full scale.
- ``bits`` declares how many bits of an integer image hold data (``bits=12``: values ≤ 4095).

Every user error (missing, unreadable or corrupt file, empty folder, values above the declared
bits) raises :class:`ImageReadError`, a ``ValueError`` with a one-line message naming the file.

Results
-------
:func:`write_csv` and :func:`write_json` take numpy/JAX scalars and arrays; NaN becomes an empty
CSV cell or JSON ``null``.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import json
import logging
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "IMAGE_EXTENSIONS",
    "Frame",
    "ImageReadError",
    "count_frames",
    "full_scale",
    "iter_frames",
    "read_image",
    "read_stack",
    "write_csv",
    "write_image",
    "write_json",
    "write_stack",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
"""Extensions (case-insensitive) of the image files taken from a folder or a glob pattern."""

_LUMA = np.array([0.2126, 0.7152, 0.0722])  # ITU-R BT.709
_TIFF_COMPRESSION = {None: None, "none": None, "deflate": "zlib", "zlib": "zlib", "lzw": "lzw"}


class ImageReadError(ValueError):
    """An image (or folder of images) cannot be read; the message is one line naming the file."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame of an image sequence.

    Attributes
    ----------
    index : position in the sequence, from 0.
    file : the file it came from; ``"stack.tif#3"`` for page 3 (from 0) of a multi-page TIFF.
    image : the image (see :func:`read_image` for dtype and gray conversion); None when it
        could not be read (only with ``iter_frames(..., errors="keep")``).
    error : None, or the one-line reason the frame could not be read.
    """

    index: int
    file: str
    image: np.ndarray | None
    error: str | None = None


# -- helpers --------------------------------------------------------------------------------


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _fail(file, problem: str) -> ImageReadError:
    return ImageReadError(f"cannot read image '{file}': {problem}")


def _sniff(path: Path) -> str:
    """'tiff', 'png', 'jpeg' or 'bmp' from the magic bytes; ImageReadError otherwise."""
    if not path.exists():
        raise _fail(path, "no such file")
    if path.is_dir():
        raise _fail(path, "is a folder (use iter_frames to read a folder of frames)")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as err:
        raise _fail(path, _one_line(err)) from None
    if not head:
        raise _fail(path, "empty file")
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if head == b"\x89PNG\r\n\x1a\n":
        return "png"
    if head[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if head[:2] == b"BM":
        return "bmp"
    raise _fail(path, "not a PNG/JPEG/TIFF/BMP image")


def _needs_imagecodecs(err: BaseException) -> bool:
    return "imagecodecs" in str(err)


def _native(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return a.astype(a.dtype.newbyteorder("=")) if not a.dtype.isnative else a


def _pil_array(im) -> np.ndarray:
    """numpy array of a Pillow image: gray, gray+alpha, RGB or RGBA, native byte order."""
    mode = im.mode
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    elif mode == "1":
        im = im.convert("L")
    elif mode == "PA":
        im = im.convert("RGBA")
    elif mode not in ("L", "LA", "RGB", "RGBA", "I", "F") and not mode.startswith("I;16"):
        im = im.convert("RGB")  # CMYK, YCbCr, ...
    a = _native(np.asarray(im))
    if mode == "I" and im.format == "PNG" and a.size and a.min() >= 0 and a.max() < 2**16:
        a = a.astype(np.uint16)  # 16-bit PNG opened as 32-bit by some Pillow versions
    return a


def _check_bits(image: np.ndarray, bits: int | None, file) -> None:
    if bits is None:
        return
    fs = full_scale(image.dtype, bits)  # validates bits against the dtype
    if image.dtype == bool or image.size == 0:
        return
    peak = np.nanmax(image) if image.dtype.kind == "f" else image.max()
    if np.isfinite(peak) and peak > fs:
        raise ImageReadError(
            f"image '{file}' holds values up to {peak:g}, above the {bits}-bit full scale {fs:g}"
        )


def _finish(image: np.ndarray, bits: int | None, gray: bool, file) -> np.ndarray:
    """Shape checks, bits check, gray conversion."""
    if image.ndim == 3 and image.shape[-1] not in (1, 2, 3, 4) and image.shape[0] in (3, 4):
        image = np.moveaxis(image, 0, -1)  # planar RGB
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[-1] not in (2, 3, 4)):
        raise _fail(file, f"unsupported image shape {image.shape} (expected H×W or H×W×3/4)")
    if image.dtype.kind not in "biuf":
        raise _fail(file, f"unsupported pixel type {image.dtype}")
    try:
        _check_bits(image, bits, file)
    except ValueError as err:
        if isinstance(err, ImageReadError):
            raise
        raise ImageReadError(f"image '{file}': {err}") from None
    if gray and image.ndim == 3:
        if image.shape[-1] == 2:
            image = image[..., 0]
        else:
            image = image[..., :3].astype(np.float64) @ _LUMA
    return image


@contextlib.contextmanager
def _quiet_tifffile():
    """Mute tifffile's log warnings on damaged files (the error says what went wrong)."""
    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def _open_tiff(path: Path):
    """An open TiffFile with at least one page; tifffile's own log warnings are muted."""
    import tifffile

    try:
        with _quiet_tifffile():
            tif = tifffile.TiffFile(path)
            n = len(tif.pages)
    except Exception as err:
        raise _fail(path, f"corrupt TIFF ({_one_line(err)})") from None
    if n == 0:
        tif.close()
        raise _fail(path, "corrupt TIFF (no readable page)")
    return tif


def _tiff_page(tif, index: int, path: Path) -> np.ndarray:
    try:
        with _quiet_tifffile():
            return _native(tif.pages[index].asarray())
    except Exception as err:
        if _needs_imagecodecs(err):
            return _pil_tiff_page(path, index)
        raise _fail(path, f"corrupt TIFF page {index} ({_one_line(err)})") from None


def _pil_tiff_page(path: Path, index: int) -> np.ndarray:
    """Fallback for TIFF codecs tifffile cannot decode without imagecodecs (LZW, PackBits)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.seek(index)
            return _pil_array(im)
    except Exception as err:
        raise _fail(
            path, f"TIFF compression needs imagecodecs (pip install imagecodecs): {_one_line(err)}"
        ) from None


def _read_raster(path: Path, page: int = 0) -> np.ndarray:
    kind = _sniff(path)
    if kind == "tiff":
        with _open_tiff(path) as tif:
            n = len(tif.pages)
            if not 0 <= page < n:
                raise _fail(path, f"no page {page} (the TIFF has {n})")
            return _tiff_page(tif, page, path)
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            return _pil_array(im)
    except Exception as err:
        raise _fail(path, f"corrupt {kind.upper()} ({_one_line(err)})") from None


# -- reading --------------------------------------------------------------------------------


def full_scale(image_or_dtype: Any, bits: int | None = None) -> float:
    """Full-scale value (DN) of an image or dtype.

    Parameters
    ----------
    image_or_dtype : an array (numpy or JAX), a dtype, or a dtype name.
    bits : bits of data per pixel; when given the full scale is ``2**bits − 1`` (4095 for 12-bit
        data in uint16, also for a float image in that DN scale).

    Returns
    -------
    ``2**bits − 1`` when ``bits`` is given; else the dtype maximum for integers (255, 65535),
    1.0 for floats and bool.
    """
    x = image_or_dtype
    dtype = np.dtype(x if isinstance(x, (type, str, np.dtype)) else getattr(x, "dtype", x))
    if bits is not None:
        if isinstance(bits, bool) or not isinstance(bits, (int, np.integer)) or not 1 <= bits <= 64:
            raise ValueError(f"bits must be an integer from 1 to 64, got {bits!r}")
        if dtype.kind in "iu" and bits > dtype.itemsize * 8 - (dtype.kind == "i"):
            raise ValueError(f"a {dtype} image cannot hold {bits}-bit data")
        if dtype.kind == "b" and bits != 1:
            raise ValueError(f"a bool image cannot hold {bits}-bit data")
        return float(2 ** int(bits) - 1)
    if dtype.kind in "iu":
        return float(np.iinfo(dtype).max)
    if dtype.kind in "fb":
        return 1.0
    raise ValueError(f"no full scale for dtype {dtype}")


def read_image(path: str | os.PathLike, bits: int | None = None, gray: bool = True) -> np.ndarray:
    """Read one image (the first page of a multi-page TIFF).

    Parameters
    ----------
    path : PNG, JPEG, BMP or TIFF file (8/12/16-bit integer or float).
    bits : declared data bits of an integer image (12 for a 12-bit sensor in uint16); raises
        when a value exceeds ``2**bits − 1`` or the dtype is too small.
    gray : convert RGB/RGBA to float64 luminance in the input's DN scale (module docstring);
        ``False`` returns the stored array (H×W, H×W×2/3/4).

    Returns
    -------
    ``img[row, col]`` in its native dtype (float64 after an RGB conversion).

    Raises
    ------
    ImageReadError : missing, unreadable or corrupt file, or values above ``bits``.
    """
    p = Path(path)
    return _finish(_read_raster(p), bits, gray, p)


def read_stack(
    source: str | os.PathLike | Sequence[str | os.PathLike],
    bits: int | None = None,
    gray: bool = True,
) -> np.ndarray:
    """All frames of ``source`` (see :func:`iter_frames`) stacked on a first axis.

    Raises :class:`ImageReadError` when the frames differ in shape or dtype.
    """
    frames = list(iter_frames(source, bits=bits, gray=gray))
    first = frames[0].image
    for fr in frames[1:]:
        if fr.image.shape != first.shape or fr.image.dtype != first.dtype:
            raise ImageReadError(
                f"cannot stack image '{fr.file}': {fr.image.shape} {fr.image.dtype} differs "
                f"from the first frame's {first.shape} {first.dtype}"
            )
    return np.stack([fr.image for fr in frames])


def _natural_key(text: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text.lower())]


def _is_image_name(p: Path) -> bool:
    return p.suffix.lower() in IMAGE_EXTENSIONS


def _resolve(source) -> list[Path]:
    """Files of a source: a file, a folder, a glob pattern, or a sequence of paths."""
    if isinstance(source, (list, tuple)):
        files = [Path(s) for s in source]
        if not files:
            raise ImageReadError("cannot read images: the list of files is empty")
        return files
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"source must be a path, a glob pattern or a list of paths, not {source!r}")
    p = Path(source)
    if p.is_dir():
        files = sorted(
            (f for f in p.iterdir() if f.is_file() and _is_image_name(f)),
            key=lambda f: _natural_key(f.name),
        )
        if not files:
            exts = "/".join(e[1:] for e in IMAGE_EXTENSIONS)
            raise ImageReadError(f"cannot read images in folder '{p}': no {exts} files")
        return files
    if p.exists() or not any(ch in str(source) for ch in "*?["):
        _sniff(p)  # a clear error for a missing or non-image file
        return [p]
    files = sorted(
        (Path(f) for f in glob.glob(str(source)) if Path(f).is_file() and _is_image_name(Path(f))),
        key=lambda f: _natural_key(str(f)),
    )
    if not files:
        raise ImageReadError(f"cannot read images '{source}': no image file matches the pattern")
    return files


def _page_count(path: Path, errors: str = "raise") -> int:
    try:
        if _sniff(path) != "tiff":
            return 1
        with _open_tiff(path) as tif:
            return len(tif.pages)
    except ImageReadError:
        if errors == "raise":
            raise
        return 1  # an unreadable file is one (bad) frame


def _check_errors(errors: str) -> None:
    if errors not in ("raise", "keep"):
        raise ValueError(f"errors must be 'raise' or 'keep', got {errors!r}")


def count_frames(source: str | os.PathLike | Sequence[str | os.PathLike],
                 errors: str = "raise") -> int:
    """Number of frames :func:`iter_frames` yields, without decoding the images.

    ``errors="keep"`` counts an unreadable file as one frame, as ``iter_frames`` yields it.
    """
    _check_errors(errors)
    return sum(_page_count(f, errors) for f in _resolve(source))


def iter_frames(
    source: str | os.PathLike | Sequence[str | os.PathLike],
    bits: int | None = None,
    gray: bool = True,
    *,
    start: int = 0,
    errors: str = "raise",
) -> Iterator[Frame]:
    """Iterate over the frames of an image sequence.

    Parameters
    ----------
    source : an image file; a multi-page TIFF (one frame per page); a folder (its files with
        extension png/jpg/jpeg/tif/tiff/bmp, any case, in natural order: ``frame2`` before
        ``frame10``; other files ignored); a glob pattern (matches filtered and sorted the same
        way); or a list of files, in the given order.
    bits, gray : as in :func:`read_image`, for every frame.
    start : index of the first frame to yield; earlier frames are skipped without decoding
        (a TIFF's pages are counted, not read).
    errors : ``"raise"``: an unreadable frame raises :class:`ImageReadError` (and ends the
        iteration); ``"keep"``: it is yielded as a :class:`Frame` with ``image=None`` and its
        ``error``, and the iteration goes on (an unreadable file counts as one frame).

    Returns
    -------
    An iterator of :class:`Frame`. The source is resolved at the call (so a missing file or an
    empty folder raises :class:`ImageReadError` at once); each image is decoded when reached.
    """
    _check_errors(errors)
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or start < 0:
        raise ValueError(f"start must be an integer ≥ 0, got {start!r}")
    files = _resolve(source)

    def decoded(index: int, name: str, f: Path, tif, page: int) -> Frame:
        try:
            raster = _read_raster(f) if tif is None else _tiff_page(tif, page, f)
            return Frame(index, name, _finish(raster, bits, gray, name))
        except ImageReadError as err:
            if errors == "raise":
                raise
            return Frame(index, name, None, str(err))

    def frames() -> Iterator[Frame]:
        index = 0
        for f in files:
            try:
                tif = _open_tiff(f) if _sniff(f) == "tiff" else None
            except ImageReadError as err:
                if errors == "raise":
                    raise
                if index >= start:
                    yield Frame(index, str(f), None, str(err))
                index += 1
                continue
            if tif is None:
                if index >= start:
                    yield decoded(index, str(f), f, None, 0)
                index += 1
                continue
            with tif:
                n = len(tif.pages)
                for k in range(max(0, start - index), n):
                    yield decoded(index + k, f"{f}#{k}" if n > 1 else str(f), f, tif, k)
                index += n

    return frames()


# -- writing images -------------------------------------------------------------------------


def _output_array(image, bits: int | None, fmt: str) -> np.ndarray:
    """Convert to the stored dtype: uint8/uint16 (rounded, clipped) or float (TIFF only)."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[-1] not in (2, 3, 4)) or a.size == 0:
        raise ValueError(f"an image must be H×W or H×W×2/3/4, got shape {a.shape}")
    if a.dtype == bool:
        if bits is None:
            return a.astype(np.uint8) * np.uint8(255)
        a = a * (2.0 ** min(int(bits), 16) - 1)
    if bits is None:
        if a.dtype in (np.uint8, np.uint16) or (fmt == "tiff" and a.dtype.kind == "f"):
            return a
        raise ValueError(
            f"cannot write a {a.dtype} image as {fmt.upper()} without bits= (8 or 16, or 12 for "
            "12-bit data in 16 bits)"
        )
    if isinstance(bits, bool) or not isinstance(bits, (int, np.integer)) or not 1 <= bits <= 16:
        raise ValueError(f"bits must be an integer from 1 to 16, got {bits!r}")
    if a.dtype.kind not in "biuf":
        raise ValueError(f"cannot write a {a.dtype} image")
    if a.dtype.kind == "f":
        if np.isnan(a).any():
            raise ValueError("cannot write an image holding NaN as integers")
        a = np.rint(a)
    out = np.uint8 if bits <= 8 else np.uint16
    return np.clip(a, 0, 2**bits - 1).astype(out)


def _compression(compression) -> str | None:
    key = compression.lower() if isinstance(compression, str) else compression
    if key not in _TIFF_COMPRESSION:
        raise ValueError(f"compression must be None, 'deflate' or 'lzw', got {compression!r}")
    return _TIFF_COMPRESSION[key]


def _has_imagecodecs() -> bool:
    try:
        import imagecodecs  # noqa: F401
    except ImportError:
        return False
    return True


def _write_tiff(path: Path, pages: list[np.ndarray], compression) -> None:
    codec = _compression(compression)
    if codec == "lzw" and not _has_imagecodecs():
        _write_tiff_lzw_pillow(path, pages)
        return
    import tifffile

    with tifffile.TiffWriter(path) as tif:
        for a in pages:
            photometric = "rgb" if a.ndim == 3 and a.shape[-1] in (3, 4) else "minisblack"
            extra = ("unassalpha",) if a.ndim == 3 and a.shape[-1] in (2, 4) else None
            tif.write(
                a, photometric=photometric, compression=codec, extrasamples=extra, contiguous=False
            )


def _write_tiff_lzw_pillow(path: Path, pages: list[np.ndarray]) -> None:
    """LZW without imagecodecs: Pillow's libtiff (uint8 gray/RGB/RGBA, uint16 or float32 gray)."""
    from PIL import Image, features

    if not features.check("libtiff"):
        raise ValueError("LZW TIFF writing needs imagecodecs (pip install imagecodecs)")
    ims = []
    for a in pages:
        gray = a.ndim == 2 and a.dtype in (np.uint8, np.uint16, np.float32)
        colour = a.ndim == 3 and a.shape[-1] in (3, 4) and a.dtype == np.uint8
        if not (gray or colour):
            raise ValueError(
                f"LZW TIFF of a {a.dtype} {'×'.join(map(str, a.shape))} image needs imagecodecs "
                "(pip install imagecodecs); use compression='deflate'"
            )
        ims.append(Image.fromarray(a))
    ims[0].save(path, format="TIFF", compression="tiff_lzw", save_all=True, append_images=ims[1:])


def write_image(
    path: str | os.PathLike,
    image: Any,
    bits: int | None = None,
    compression: str | None = None,
) -> Path:
    """Write a PNG or TIFF image (format from the extension).

    Parameters
    ----------
    path : ``.png``, ``.tif`` or ``.tiff``.
    image : H×W (or H×W×3/4 RGB(A)) array, numpy or JAX.
    bits : stored data bits. ``None`` keeps uint8/uint16 (and float, TIFF only; bool becomes
        uint8 0/255); otherwise values are rounded and clipped to [0, 2**bits − 1] and stored
        as uint8 (bits ≤ 8) or uint16 (``bits=12``: 12-bit data in 16 bits).
    compression : TIFF only: ``None``, ``"deflate"`` (zlib, no extra package) or ``"lzw"``
        (imagecodecs when installed, else Pillow's libtiff for uint8, uint16 and float32 gray
        and uint8 RGB(A)).

    Returns
    -------
    The path written.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext == ".png":
        if compression is not None:
            raise ValueError("compression= applies to TIFF files only")
        a = _output_array(image, bits, "png")
        if a.dtype == np.uint16 and a.ndim == 3:
            raise ValueError("16-bit colour PNG is not supported; write a TIFF")
        from PIL import Image

        Image.fromarray(a).save(p, format="PNG")
    elif ext in (".tif", ".tiff"):
        _write_tiff(p, [_output_array(image, bits, "tiff")], compression)
    else:
        raise ValueError(f"write_image writes .png, .tif or .tiff files, not '{p.name}'")
    return p


def write_stack(
    path: str | os.PathLike,
    images: Any,
    bits: int | None = None,
    compression: str | None = None,
) -> Path:
    """Write a multi-page TIFF, one page per image (a sequence of images or an N×H×W array).

    ``bits`` and ``compression`` as in :func:`write_image`; the pages must share a dtype.
    """
    p = Path(path)
    if p.suffix.lower() not in (".tif", ".tiff"):
        raise ValueError(f"write_stack writes .tif or .tiff files, not '{p.name}'")
    pages = [_output_array(a, bits, "tiff") for a in images]
    if not pages:
        raise ValueError("write_stack needs at least one image")
    if len({a.dtype for a in pages}) > 1:
        raise ValueError("the pages of a stack must share a dtype (pass bits=)")
    _write_tiff(p, pages, compression)
    return p


# -- writing results ------------------------------------------------------------------------


def _to_python(obj: Any) -> Any:
    """numpy/JAX scalars and arrays → Python numbers and (nested) lists; NaN/±inf → None."""
    if obj is None or isinstance(obj, bool):
        return obj
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, float):  # np.float64 included
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, np.generic) or (hasattr(obj, "__array__") and hasattr(obj, "dtype")):
        a = np.asarray(obj)
        if a.dtype.kind == "c":
            raise TypeError(f"cannot write complex values ({a.dtype}); split real and imag")
        if a.dtype.kind not in "biuf":
            return _to_python(a.tolist())
        return _to_python(a.item() if a.ndim == 0 else a.tolist())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, Mapping):
        return {str(_to_python(k)): _to_python(v) for k, v in obj.items()}
    if hasattr(obj, "_asdict"):  # NamedTuple
        return _to_python(obj._asdict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_python(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_to_python(v) for v in obj]
    if isinstance(obj, complex):
        raise TypeError("cannot write complex values; split real and imag")
    raise TypeError(f"cannot write a {type(obj).__name__} ({obj!r:.60})")


def _csv_cell(value: Any) -> str:
    v = _to_python(value)
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, allow_nan=False)
    return str(v)


def write_csv(
    path: str | os.PathLike,
    rows: Iterable[Mapping[str, Any]],
    fieldnames: Sequence[str] | None = None,
    append: bool = False,
) -> Path:
    """Write result rows (dicts) to a CSV file with a header line.

    Parameters
    ----------
    rows : one mapping per row; missing keys give empty cells. Values may be numpy/JAX scalars
        (written as Python numbers, floats at full precision) or arrays (JSON lists); NaN, ±inf
        and None give empty cells.
    fieldnames : column order; by default the keys in order of first appearance (or, when
        appending, the existing header).
    append : add to an existing file (its header must match) instead of overwriting.

    Returns
    -------
    The path written.
    """
    p = Path(path)
    rows = list(rows)
    header = None
    if append and p.is_file() and p.stat().st_size > 0:
        with open(p, newline="", encoding="utf-8") as f:
            header = next(csv.reader(f), None)
    if fieldnames is not None:
        fieldnames = [str(k) for k in fieldnames]
        if header is not None and header != fieldnames:
            raise ValueError(f"cannot append to '{p}': its columns are {header}, not {fieldnames}")
    elif header is not None:
        fieldnames = header
    else:
        fieldnames = list(dict.fromkeys(str(k) for r in rows for k in r))
    known = set(fieldnames)
    for r in rows:
        extra = [str(k) for k in r if str(k) not in known]
        if extra:
            raise ValueError(f"row keys {extra} are not columns of '{p}' ({fieldnames})")
    with open(p, "a" if header is not None else "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        if header is None:
            writer.writerow(fieldnames)
        for r in rows:
            cells = {str(k): v for k, v in r.items()}
            writer.writerow([_csv_cell(cells.get(k)) for k in fieldnames])
    return p


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    """Write ``obj`` as strict JSON (UTF-8).

    numpy/JAX scalars and arrays become numbers and nested lists, NaN and ±inf ``null``,
    NamedTuples and dataclasses (eqx Modules) objects of their fields, paths strings.

    Returns
    -------
    The path written.
    """
    p = Path(path)
    text = json.dumps(_to_python(obj), indent=indent, allow_nan=False, ensure_ascii=False)
    p.write_text(text + "\n", encoding="utf-8")
    return p
