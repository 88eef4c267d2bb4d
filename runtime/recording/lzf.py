"""LZF decoding for PCD's binary_compressed data: the `lzf` module's C decoder when it is
installed (python-lzf or python-neo-lzf, the `pcd` extra), else a pure-Python decoder of
liblzf's format, so that the base runtime reads every PCD with numpy alone."""

from __future__ import annotations

from .fields import CloudError

try:  # a C decoder when installed (pypcd4 pulls python-neo-lzf); the pure-Python one otherwise
    import lzf as _lzf
except ImportError:  # pragma: no cover - depends on the environment
    _lzf = None


def lzf_decompress(data: bytes, size: int, *, name: str = "the PCD data") -> bytes:
    """Decode LZF `data` into exactly `size` bytes: the `lzf` module's C decoder when installed,
    else `lzf_decompress_python`.

    Raises:
        CloudError: data that does not decode, or decodes to another size.
    """
    if _lzf is None:
        return lzf_decompress_python(data, size, name=name)
    try:
        out = _lzf.decompress(bytes(data), size) if size else b""
    except ValueError as err:
        raise CloudError(f"{name}: the LZF data does not decode ({err}): a damaged file") from None
    if out is None:
        raise CloudError(
            f"{name}: the LZF data decodes to more than the {size:,} bytes it says: a damaged file"
        )
    if len(out) != size:
        raise CloudError(
            f"{name}: the LZF data decodes to {len(out):,} bytes, but says {size:,}: a damaged "
            "or truncated file"
        )
    return out


def lzf_decompress_python(data: bytes, size: int, *, name: str = "the PCD data") -> bytes:
    """Decode LZF (liblzf's format) into exactly `size` bytes, in pure Python.

    The data is a run of items, each opened by a control byte c: c < 32 copies the next c + 1
    bytes (a literal run); otherwise it repeats `length` bytes that lie `offset` bytes back in
    the output, length = (c >> 5) + 2 (c >> 5 == 7: plus the next byte), offset = ((c & 31) << 8)
    + the next byte + 1 (a reference shorter than its length repeats its bytes).

    Raises:
        CloudError: a run or reference cut off by the data's end, a reference before the
            output's start, or an output of another size than `size`.
    """
    data = bytes(data)
    out = bytearray()
    i, end = 0, len(data)
    while i < end:
        c = data[i]
        i += 1
        if c < 32:
            run = c + 1
            if i + run > end:
                raise CloudError(
                    f"{name}: an LZF literal run of {run} bytes at byte {i - 1:,} passes the "
                    f"data's end ({end:,} bytes): damaged or truncated LZF data"
                )
            out += data[i : i + run]
            i += run
        else:
            length = c >> 5
            if length == 7:
                length += data[i] if i < end else 0
                i += 1
            if i >= end:
                raise CloudError(
                    f"{name}: an LZF back-reference at byte {end - 1:,} is cut off by the "
                    "data's end: damaged or truncated LZF data"
                )
            back = ((c & 31) << 8) + data[i] + 1
            i += 1
            length += 2
            start = len(out) - back
            if start < 0:
                raise CloudError(
                    f"{name}: an LZF back-reference {back:,} bytes back at output byte "
                    f"{len(out):,} points before the output's start: damaged LZF data"
                )
            if back >= length:
                out += out[start : start + length]
            else:  # overlapping: the last `back` bytes repeat
                reps, rest = divmod(length, back)
                chunk = out[start:]
                out += chunk * reps + chunk[:rest]
        if len(out) > size:
            raise CloudError(
                f"{name}: the LZF data decodes to more than the {size:,} bytes it says (byte "
                f"{i:,} of {end:,}): a damaged file"
            )
    if len(out) != size:
        raise CloudError(
            f"{name}: the LZF data decodes to {len(out):,} bytes, but says {size:,}: a damaged "
            "or truncated file"
        )
    return bytes(out)
