"""Point-cloud file readers: KITTI ``.bin``, ``.npy``, ``.pcd`` and ``.ply``.

Each reader returns ``(points [N, 3] float32, intensity [N] float32 | None)``.

- ``.npy``: ``[N, 3]`` (x, y, z) or ``[N, 4]`` (x, y, z, intensity).
- ``.pcd``: header ``FIELDS``/``SIZE``/``TYPE``/``COUNT``/``WIDTH``/``HEIGHT``/``POINTS``/``DATA``
  with ``DATA ascii``, ``binary`` or ``binary_compressed`` (LZF, fields stored one after the
  other); needs fields ``x y z``, optional ``intensity``.
- ``.ply``: ``format ascii 1.0`` or ``binary_little_endian 1.0`` (big endian too), element
  ``vertex`` with properties ``x y z`` and optional ``intensity``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from c2f_jax.datasets.errors import DatasetError
from c2f_jax.datasets.io import PathLike, _existing, read_kitti_bin

Points = tuple[np.ndarray, np.ndarray | None]

INTENSITY_FIELDS = ("intensity", "remission", "reflectance", "i")


def _split_fields(data: np.ndarray, names, path: Path) -> Points:
    """Structured array or column dict -> (xyz, intensity) for named fields."""
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise DatasetError(f"{path}: no field(s) {missing} among {list(names)}")
    xyz = np.stack([np.asarray(data[a], np.float32).reshape(-1) for a in "xyz"], axis=1)
    key = next((k for k in INTENSITY_FIELDS if k in names), None)
    intensity = None if key is None else np.asarray(data[key], np.float32).reshape(-1)
    return xyz, intensity


def read_bin(path: PathLike) -> Points:
    data = read_kitti_bin(path)
    return np.ascontiguousarray(data[:, :3]), np.ascontiguousarray(data[:, 3])


def read_npy(path: PathLike) -> Points:
    path = _existing(path, "scan file")
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise DatasetError(f"{path}: not a readable .npy array ({err})") from err
    if data.dtype.names:
        return _split_fields(data, data.dtype.names, path)
    if data.ndim != 2 or data.shape[1] not in (3, 4):
        raise DatasetError(f"{path}: array of shape {data.shape}, expected [N, 3] or [N, 4]")
    data = data.astype(np.float32, copy=False)
    intensity = np.ascontiguousarray(data[:, 3]) if data.shape[1] == 4 else None
    return np.ascontiguousarray(data[:, :3]), intensity


# --- PCD ---------------------------------------------------------------------------------------

_PCD_TYPES = {"F": "f", "I": "i", "U": "u"}


def _read_header(path: Path, raw: bytes, end: Callable[[str], bool], limit: int = 64):
    """Header lines (decoded, stripped) up to and including the line where ``end`` holds,
    and the byte offset of the data after it."""
    lines, offset = [], 0
    for _ in range(limit):
        cut = raw.find(b"\n", offset)
        if cut < 0:
            break
        line = raw[offset:cut].decode("ascii", errors="replace").strip()
        offset = cut + 1
        lines.append(line)
        if end(line):
            return lines, offset
    raise DatasetError(f"{path}: header not terminated within {limit} lines")


def _pcd_field(name: str, size: str, kind: str, count: str) -> tuple:
    base = f"<{_PCD_TYPES[kind.upper()]}{int(size)}"
    return (name, base, (int(count),)) if int(count) > 1 else (name, base)


def read_pcd(path: PathLike) -> Points:
    path = _existing(path, "scan file")
    raw = path.read_bytes()
    lines, offset = _read_header(path, raw, lambda line: line.upper().startswith("DATA"))
    header = {}
    for line in lines:
        if line and not line.startswith("#"):
            key, *values = line.split()
            header[key.upper()] = values
    fields = header.get("FIELDS")
    if not fields:
        raise DatasetError(f"{path}: PCD header has no FIELDS line")
    n_fields = len(fields)
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * n_fields)
    if not (len(sizes) == len(types) == len(counts) == n_fields):
        raise DatasetError(f"{path}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ")
    try:
        if "POINTS" in header:
            n_points = int(header["POINTS"][0])
        else:
            n_points = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        dtype = np.dtype([_pcd_field(*spec) for spec in zip(fields, sizes, types, counts)])
    except (KeyError, ValueError, TypeError, IndexError) as err:
        raise DatasetError(f"{path}: bad PCD header SIZE/TYPE/COUNT/POINTS ({err})") from err
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    if mode == "binary":
        if len(raw) - offset < n_points * dtype.itemsize:
            raise DatasetError(
                f"{path}: binary PCD data holds {len(raw) - offset} bytes, "
                f"{n_points} points of {dtype.itemsize} bytes need {n_points * dtype.itemsize}"
            )
        data = np.frombuffer(raw, dtype=dtype, count=n_points, offset=offset)
        return _split_fields(data, fields, path)
    if mode == "binary_compressed":
        return _split_fields(
            _pcd_compressed_columns(path, raw, offset, dtype, n_points), fields, path
        )
    if mode == "ascii":
        table = _ascii_rows(path, raw[offset:], sum(int(c) for c in counts), n_points)
        columns, start = {}, 0
        for name, c in zip(fields, counts):
            columns[name] = table[:, start : start + int(c)][:, 0]
            start += int(c)
        return _split_fields(columns, fields, path)
    raise DatasetError(
        f"{path}: PCD 'DATA {mode}' is not supported (use ascii, binary or binary_compressed)"
    )


def _pcd_compressed_columns(
    path: Path, raw: bytes, offset: int, dtype: np.dtype, n_points: int
) -> dict[str, np.ndarray]:
    """Columns of a ``binary_compressed`` body: two uint32 sizes, then LZF of the field-major data."""
    if len(raw) - offset < 8:
        raise DatasetError(f"{path}: binary_compressed PCD has no size words after the header")
    packed, size = (int(v) for v in np.frombuffer(raw, "<u4", count=2, offset=offset))
    if size != n_points * dtype.itemsize:
        raise DatasetError(
            f"{path}: binary_compressed PCD unpacks to {size} bytes, "
            f"{n_points} points of {dtype.itemsize} bytes need {n_points * dtype.itemsize}"
        )
    body = raw[offset + 8 : offset + 8 + packed]
    if len(body) < packed:
        raise DatasetError(
            f"{path}: binary_compressed PCD is truncated ({len(body)} of {packed} bytes)"
        )
    data = lzf_decompress(body, size, str(path))
    columns, start = {}, 0
    for name in dtype.names:
        field = dtype.fields[name][0]
        base, count = field.base, int(np.prod(field.shape)) if field.shape else 1
        column = np.frombuffer(data, base, count=n_points * count, offset=start)
        columns[name] = column.reshape(n_points, count)[:, 0]
        start += n_points * count * base.itemsize
    return columns


def lzf_decompress(data: bytes, size: int, source: str = "LZF data") -> bytes:
    """Decode an LZF stream (literal runs and back references) into exactly ``size`` bytes."""
    out = bytearray()
    ip, n = 0, len(data)
    try:
        while ip < n:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:
                run = data[ip : ip + ctrl + 1]
                if len(run) != ctrl + 1:
                    raise IndexError("literal run past the end")
                out += run
                ip += ctrl + 1
                continue
            length = ctrl >> 5
            if length == 7:
                length += data[ip]
                ip += 1
            back = ((ctrl & 0x1F) << 8) + data[ip] + 1
            ip += 1
            length += 2
            ref = len(out) - back
            if ref < 0:
                raise IndexError("back reference before the start")
            if back >= length:
                out += out[ref : ref + length]
            else:
                for k in range(length):
                    out.append(out[ref + k])
    except IndexError as err:
        raise DatasetError(f"{source}: corrupt LZF data at byte {ip} ({err})") from err
    if len(out) != size:
        raise DatasetError(f"{source}: LZF data unpacks to {len(out)} bytes, expected {size}")
    return bytes(out)


def _ascii_rows(path: Path, body: bytes, width: int, n_rows: int) -> np.ndarray:
    lines = [line.split() for line in body.decode("ascii", errors="replace").splitlines()]
    lines = [fields for fields in lines if fields][:n_rows]
    if len(lines) < n_rows:
        raise DatasetError(f"{path}: header announces {n_rows} points, data has {len(lines)} lines")
    for number, fields in enumerate(lines, start=1):
        if len(fields) != width:
            raise DatasetError(
                f"{path}: data line {number} has {len(fields)} values, expected {width}"
            )
    try:
        return np.asarray(lines, dtype=np.float64).reshape(n_rows, width)
    except ValueError as err:
        raise DatasetError(f"{path}: non-numeric values in the point data") from err


# --- PLY ---------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _ply_elements(path: Path, lines: list[str]):
    """``[(name, count, [(prop, type) | (prop, "list")]), ...]`` and the format name."""
    if not lines or lines[0] != "ply":
        raise DatasetError(f"{path}: not a PLY file (first line is not 'ply')")
    fmt, elements = None, []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1][2].append((words[-1], "list"))
            elif words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise DatasetError(f"{path}: unknown PLY property type {words[1]!r}")
    if fmt not in _PLY_FORMATS:
        raise DatasetError(f"{path}: PLY format {fmt!r} is not supported")
    return fmt, elements


def read_ply(path: PathLike) -> Points:
    path = _existing(path, "scan file")
    raw = path.read_bytes()
    lines, offset = _read_header(path, raw, lambda line: line == "end_header", limit=256)
    try:
        fmt, elements = _ply_elements(path, lines)
    except (IndexError, ValueError) as err:
        raise DatasetError(f"{path}: malformed PLY header ({err})") from err
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise DatasetError(f"{path}: PLY has no 'vertex' element (elements: {names})")
    before = elements[: names.index("vertex")]
    _, count, props = elements[names.index("vertex")]
    if any(t == "list" for _, t in props) or any(t == "list" for e in before for _, t in e[2]):
        raise DatasetError(f"{path}: list properties before or in 'vertex' are not supported")
    prop_names = [p for p, _ in props]
    if fmt == "ascii":
        body = raw[offset:].decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in before)
        table = _ascii_rows(path, "\n".join(body[skip:]).encode(), len(props), count)
        return _split_fields({p: table[:, k] for k, p in enumerate(prop_names)}, prop_names, path)
    order = _PLY_FORMATS[fmt]
    offset += sum(e[1] * np.dtype([(p, order + t) for p, t in e[2]]).itemsize for e in before)
    dtype = np.dtype([(p, order + t) for p, t in props])
    if len(raw) - offset < count * dtype.itemsize:
        raise DatasetError(
            f"{path}: binary PLY data holds {max(0, len(raw) - offset)} bytes, "
            f"{count} vertices of {dtype.itemsize} bytes need {count * dtype.itemsize}"
        )
    return _split_fields(np.frombuffer(raw, dtype, count, offset), prop_names, path)


READERS: dict[str, Callable[[PathLike], Points]] = {
    ".bin": read_bin,
    ".npy": read_npy,
    ".pcd": read_pcd,
    ".ply": read_ply,
}


def read_scan(path: PathLike) -> Points:
    """Read any supported scan file by its suffix -> (points ``[N, 3]``, intensity ``[N]`` | None)."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise DatasetError(
            f"{path}: unknown scan format {path.suffix!r} (known: {sorted(READERS)})"
        )
    return reader(path)
