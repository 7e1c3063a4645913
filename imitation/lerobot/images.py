"""LeRobot image features (``dtype: "image"``): PNG files inside the parquet, as the ``datasets`` Image feature."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

#: The ``datasets`` library's Image feature, as lerobot writes ``dtype: "image"`` columns: a struct of the encoded
#: file's bytes (PNG) and a file name, with ``{"_type": "Image"}`` in the parquet's ``huggingface`` schema metadata.
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
IMAGE_HF_FEATURE = {"_type": "Image"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_hwc(shape: list) -> tuple[int, int, int]:
    """``(H, W, C)`` of an image feature's info.json shape (lerobot writes ``[H, W, C]``; ``[C, H, W]`` is accepted)."""
    if len(shape) != 3:
        raise ValueError(f"an image feature has a 3-D shape, got {shape}")
    h, w, c = shape
    return (h, w, c) if c in (1, 3, 4) or shape[0] not in (1, 3, 4) else (w, c, h)


def require_pillow():
    """Import Pillow or fail with the install line."""
    try:
        from PIL import Image
    except ImportError as err:
        raise ImportError("reading or writing LeRobot image features needs Pillow: `pip install pillow`; or leave "
                          "them out (load_lerobot(..., exclude=[...]))") from err
    return Image


def encode_png(frames: np.ndarray, compress_level: int = 6) -> list[bytes]:
    """PNG files of ``uint8 [T, H, W, C]`` frames (C = 1, 3 or 4), with Pillow at lerobot's level for images (6)."""
    import io

    Image = require_pillow()
    out = []
    for frame in frames:
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(frame[..., 0] if frame.shape[-1] == 1 else frame)).save(
            buffer, format="PNG", compress_level=compress_level)
        out.append(buffer.getvalue())
    return out


def decode_png(data: bytes, hwc: tuple[int, int, int]) -> np.ndarray:
    """One encoded image as ``uint8 [H, W, C]``; ValueError (the reason) when it is corrupt or not of shape ``hwc``."""
    import io

    Image = require_pillow()
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            array = np.asarray(image)
    except (OSError, SyntaxError, ValueError) as err:  # Pillow's errors for truncated and corrupt files
        raise ValueError(f"Pillow cannot decode it ({type(err).__name__}: {err})") from err
    if array.ndim == 2:
        array = array[..., None]
    if array.dtype != np.uint8 or array.shape != hwc:
        raise ValueError(f"it decodes to {array.dtype} {list(array.shape)} (mode {image.mode}), not uint8 {list(hwc)} "
                         "as meta/info.json declares")
    return array


def check_image_column(column: pa.ChunkedArray | pa.Array, hwc: tuple[int, int, int]) -> tuple[pa.Array, int | None,
                                                                                                str | None]:
    """The bytes of an image column, and the first row that is not a PNG of size ``hwc`` (None) with the reason.

    Vectorised: reads the PNG signature and the IHDR width and height, not the pixels (decoding checks those).
    """
    if not pa.types.is_struct(column.type) or column.type.get_field_index("bytes") < 0:
        return None, 0, f"is stored as {column.type}, not as images (struct<bytes: binary, path: string>)"
    if isinstance(column, pa.ChunkedArray):
        if column.nbytes >= 1 << 31:  # one array of 32-bit offsets holds < 2 GiB: 64-bit ones then
            column = column.cast(pa.struct([("bytes", pa.large_binary()), ("path", pa.large_string())]))
        column = column.combine_chunks()
    data = column.field("bytes")
    if column.null_count or data.null_count:
        row = int(np.argmax(np.asarray(column.is_null()) | np.asarray(data.is_null())))
        path = column.field("path")[row].as_py() if column.type.get_field_index("path") >= 0 else None
        what = f"holds the file name {path!r} instead of the image bytes" if path else "has no image"
        return data, row, f"{what} (rlblocks reads images embedded in the parquet files, as lerobot writes them)"
    short = pc.binary_length(data).to_numpy(zero_copy_only=False) < 24
    if short.any():
        return data, int(np.argmax(short)), "is not a PNG file (shorter than a PNG header)"
    head = pc.binary_slice(data, 0, 24)
    wide = np.int64 if pa.types.is_large_binary(head.type) else np.int32
    offsets = np.frombuffer(head.buffers()[1], wide)[head.offset:head.offset + len(head) + 1] if len(head) else [0]
    raw = np.frombuffer(head.buffers()[2], np.uint8)[offsets[0]:offsets[-1]] if len(head) else np.zeros(0, np.uint8)
    raw = raw.reshape(-1, 24)
    signed = (raw[:, :8] == np.frombuffer(PNG_SIGNATURE, np.uint8)).all(1)
    if not signed.all():
        return data, int(np.argmin(signed)), "is not a PNG file (no PNG signature)"
    width = raw[:, 16:20].copy().view(">u4")[:, 0]
    height = raw[:, 20:24].copy().view(">u4")[:, 0]
    wrong = (height != hwc[0]) | (width != hwc[1])
    if wrong.any():
        row = int(np.argmax(wrong))
        return data, row, f"is a {height[row]}x{width[row]} PNG, not {hwc[0]}x{hwc[1]} as meta/info.json declares"
    return data, None, None
