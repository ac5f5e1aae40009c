"""Writing images: PNG and TIFF (8/12/16-bit integer or float32/64), multi-page TIFF stacks."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

_TIFF_COMPRESSION = {None: None, "none": None, "deflate": "zlib", "zlib": "zlib", "lzw": "lzw"}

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
