"""Reading images: PNG, JPEG, BMP, TIFF (8/12/16-bit, float), folders, globs, multi-page TIFFs."""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from skimage.io.collection import alphanumeric_key

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
"""Extensions (case-insensitive) of the image files taken from a folder or a glob pattern."""

_LUMA = np.array([0.2126, 0.7152, 0.0722])  # ITU-R BT.709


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
    """``frame2`` before ``frame10``, case-insensitive."""
    return alphanumeric_key(text.lower())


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


def image_files(source: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """The files of an image source, in the order :func:`iter_frames` reads them: a file, a
    folder's image files (natural order), a glob pattern's matches, or a list of paths.

    :class:`ImageReadError` for a missing file, an empty folder or a pattern that matches none.
    """
    return _resolve(source)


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
