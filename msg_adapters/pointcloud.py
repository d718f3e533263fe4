"""sensor_msgs/PointCloud2 <-> NumPy structured arrays.

Field names follow PCL/ROS: x y z, rgb (float32 holding packed 0x00RRGGBB, as PCL writes it), normal_x
normal_y normal_z, radius, confidence, and any other scalar field. Points are dense rows of ``point_step``.
"""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from .errors import AdapterError, SizeError
from .stamps import make_header

_PF_TO_NP = {
    PointField.INT8: "i1",
    PointField.UINT8: "u1",
    PointField.INT16: "i2",
    PointField.UINT16: "u2",
    PointField.INT32: "i4",
    PointField.UINT32: "u4",
    PointField.FLOAT32: "f4",
    PointField.FLOAT64: "f8",
}
_NP_TO_PF = {np.dtype(v).str[1:]: k for k, v in _PF_TO_NP.items()}

SURFEL_CLOUD_FIELDS = ("x", "y", "z", "rgb", "normal_x", "normal_y", "normal_z", "radius", "confidence")


def _cloud_dtype(msg: PointCloud2) -> np.dtype:
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF_TO_NP:
            raise AdapterError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        base = np.dtype(_PF_TO_NP[f.datatype]).newbyteorder(">" if msg.is_bigendian else "<")
        names.append(f.name)
        formats.append(base if f.count <= 1 else (base, (int(f.count),)))
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    except ValueError as e:
        raise AdapterError(f"PointCloud2 fields do not fit point_step {msg.point_step}: {e}") from None


def pointcloud_to_array(msg: PointCloud2) -> np.ndarray:
    """Structured array of shape (height*width,) with the message's fields (native byte order)."""
    dt = _cloud_dtype(msg)
    n = int(msg.width) * int(msg.height)
    if msg.row_step != msg.width * msg.point_step:
        raise SizeError(f"PointCloud2 row_step {msg.row_step} != width*point_step {msg.width * msg.point_step}")
    buf = memoryview(msg.data).cast("B") if not isinstance(msg.data, np.ndarray) else msg.data.view(np.uint8)
    if len(buf) != n * msg.point_step:
        raise SizeError(f"PointCloud2 data length {len(buf)} != {n} points * point_step {msg.point_step}")
    arr = np.frombuffer(buf, dtype=dt, count=n)
    native = np.dtype([(name, dt.fields[name][0].newbyteorder("=")) for name in dt.names])
    out = np.empty(n, native)
    for name in dt.names:
        out[name] = arr[name]
    return out


def pointcloud_to_xyz(msg: PointCloud2, skip_nans: bool = True) -> np.ndarray:
    arr = pointcloud_to_array(msg)
    for k in "xyz":
        if k not in arr.dtype.names:
            raise AdapterError(f"PointCloud2 has no {k!r} field")
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
    return xyz[np.all(np.isfinite(xyz), 1)] if skip_nans else xyz


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(N,3) uint8 -> (N,) float32 whose bits are 0x00RRGGBB."""
    rgb = np.asarray(rgb, np.uint32)
    return ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).astype(np.uint32).view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    u = np.asarray(packed).astype(np.float32, copy=False).view(np.uint32)
    return np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], 1).astype(np.uint8)


def array_to_pointcloud(arr: np.ndarray, stamp=None, frame_id: str = "map") -> PointCloud2:
    """Structured array (scalar fields of any numeric type) -> unorganised PointCloud2 (height 1)."""
    if arr.dtype.names is None:
        raise AdapterError("array_to_pointcloud needs a structured array")
    packed = np.ascontiguousarray(arr.astype(np.dtype([(n, arr.dtype[n].newbyteorder("<")) for n in arr.dtype.names])))
    fields = []
    for name in packed.dtype.names:
        dt = packed.dtype[name]
        key = dt.str[1:]
        if key not in _NP_TO_PF or dt.shape:
            raise AdapterError(f"field {name!r} of dtype {dt} has no PointField type")
        fields.append(PointField(name=name, offset=packed.dtype.fields[name][1], datatype=_NP_TO_PF[key], count=1))
    n = len(packed)
    msg = PointCloud2(
        header=make_header(stamp, frame_id),
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=packed.dtype.itemsize,
        row_step=packed.dtype.itemsize * n,
        is_dense=True,
    )
    msg.data = packed.tobytes()
    return msg


def xyz_to_pointcloud(
    xyz: np.ndarray, rgb: np.ndarray | None = None, stamp=None, frame_id: str = "world", **scalars: np.ndarray
) -> PointCloud2:
    """(N,3) points (+ optional (N,3) uint8 colours packed into ``rgb``, + named (N,) or (N,3) extras:
    ``normal`` becomes normal_x/y/z) -> PointCloud2 with float32 fields."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise SizeError(f"xyz must be (N,3), got {xyz.shape}")
    n = len(xyz)
    cols = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
    if rgb is not None:
        cols.append(("rgb", pack_rgb(rgb)))
    for name, v in scalars.items():
        v = np.asarray(v)
        if v.shape == (n, 3):
            cols += [(f"{name}_{a}", v[:, i]) for i, a in enumerate("xyz")]
        elif v.shape == (n,):
            cols.append((name, v))
        else:
            raise SizeError(f"field {name!r} has shape {v.shape}, expected ({n},) or ({n},3)")
    arr = np.empty(n, [(c, "f4") for c, _ in cols])
    for c, v in cols:
        arr[c] = v
    return array_to_pointcloud(arr, stamp, frame_id)
