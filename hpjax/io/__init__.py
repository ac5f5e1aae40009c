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
One table writer and reader for every command and study: :func:`write_table` /
:func:`read_table` (CSV with a header line, or JSON lines), :func:`encode_rows` /
:func:`parse_table` for files written row by row, :func:`write_csv` (with ``append``) and
:func:`write_json`. They take numpy/JAX scalars and arrays; NaN becomes an empty CSV cell or
JSON ``null``; integer columns stay integers.
"""

from ._read import IMAGE_EXTENSIONS as IMAGE_EXTENSIONS
from ._read import Frame as Frame
from ._read import ImageReadError as ImageReadError
from ._read import count_frames as count_frames
from ._read import full_scale as full_scale
from ._read import image_files as image_files
from ._read import iter_frames as iter_frames
from ._read import read_image as read_image
from ._read import read_stack as read_stack
from ._tables import TABLE_FORMATS as TABLE_FORMATS
from ._tables import encode_rows as encode_rows
from ._tables import json_text as json_text
from ._tables import parse_table as parse_table
from ._tables import read_table as read_table
from ._tables import table_columns as table_columns
from ._tables import table_format as table_format
from ._tables import table_header as table_header
from ._tables import write_csv as write_csv
from ._tables import write_json as write_json
from ._tables import write_table as write_table
from ._write import write_image as write_image
from ._write import write_stack as write_stack

__all__ = [
    "IMAGE_EXTENSIONS", "TABLE_FORMATS", "Frame", "ImageReadError", "count_frames",
    "encode_rows", "full_scale", "image_files", "iter_frames", "json_text", "parse_table",
    "read_image", "read_stack", "read_table", "table_columns", "table_format", "table_header",
    "write_csv", "write_image", "write_json", "write_stack", "write_table",
]
