"""The one numpy <-> protobuf codec of gacgn.v1, shared by the client and the server.

Tensors are raw little-endian, row-major bytes with an explicit dtype and shape.
Transforms are 4x4 homogeneous matrices sent as 16 row-major doubles.
Decoding checks structure only (dtype, shape, byte length, finiteness when asked);
meaning (rigid transforms, masks over points) is checked by the library.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from gacgn_client.errors import FieldError
from gacgn_client.pb import grasp_planner_pb2 as pb

_TO_NUMPY: dict[int, np.dtype] = {
    pb.DATA_TYPE_FLOAT32: np.dtype("<f4"),
    pb.DATA_TYPE_FLOAT64: np.dtype("<f8"),
    pb.DATA_TYPE_BOOL: np.dtype("u1"),
    pb.DATA_TYPE_UINT8: np.dtype("u1"),
    pb.DATA_TYPE_INT32: np.dtype("<i4"),
}
_FROM_NUMPY: dict[str, int] = {
    "float32": pb.DATA_TYPE_FLOAT32,
    "float64": pb.DATA_TYPE_FLOAT64,
    "bool": pb.DATA_TYPE_BOOL,
    "uint8": pb.DATA_TYPE_UINT8,
    "int32": pb.DATA_TYPE_INT32,
}


class CodecError(FieldError, ValueError):
    """A message field that cannot be decoded. `field` is its dotted proto path."""

    default_reason = "MALFORMED_TENSOR"


def encode_tensor(array: np.ndarray) -> pb.Tensor:
    """Encode an array of float32/float64/bool/uint8/int32 as a Tensor (little-endian, C order)."""
    array = np.asarray(array)
    code = _FROM_NUMPY.get(array.dtype.name)
    if code is None:
        raise ValueError(f"unsupported dtype {array.dtype}; use one of {sorted(_FROM_NUMPY)}")
    wire = _TO_NUMPY[code]
    data = np.ascontiguousarray(array.astype(wire, copy=False)).tobytes()
    return pb.Tensor(dtype=code, shape=list(array.shape), data=data)


def decode_tensor(
    tensor: pb.Tensor,
    field: str,
    *,
    shape: Sequence[int | None] | None = None,
    dtypes: Sequence[int] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Decode a Tensor into a new, writable numpy array.

    shape: expected shape, None for a free dimension, e.g. (None, 3).
    dtypes: allowed DataType codes. BOOL tensors decode to numpy bool.
    finite: reject NaN and inf.
    Raises CodecError naming `field` when anything does not match.
    """
    if tensor.dtype not in _TO_NUMPY:
        raise CodecError(field, f"dtype {tensor.dtype} is not a supported DataType", "UNSUPPORTED_DTYPE")
    if dtypes is not None and tensor.dtype not in dtypes:
        allowed = ", ".join(pb.DataType.Name(d) for d in dtypes)
        raise CodecError(
            field, f"dtype {pb.DataType.Name(tensor.dtype)} not allowed, expected one of {allowed}", "UNSUPPORTED_DTYPE"
        )
    dims = list(tensor.shape)
    if any(d < 0 for d in dims):
        raise CodecError(field, f"shape {dims} has a negative dimension", "BAD_SHAPE")
    if shape is not None:
        if len(dims) != len(shape) or any(e is not None and e != d for e, d in zip(shape, dims, strict=True)):
            want = "(" + ", ".join("N" if e is None else str(e) for e in shape) + ")"
            raise CodecError(field, f"shape {tuple(dims)} does not match {want}", "BAD_SHAPE")
    wire = _TO_NUMPY[tensor.dtype]
    count = math.prod(int(d) for d in dims)  # Python ints: a shape whose product overflows int64 is just too large
    expected = count * wire.itemsize
    if len(tensor.data) != expected:
        raise CodecError(
            field,
            f"data has {len(tensor.data)} bytes but shape {tuple(dims)} of {pb.DataType.Name(tensor.dtype)} "
            f"needs {expected}",
            "BYTE_LENGTH_MISMATCH",
        )
    array = np.frombuffer(tensor.data, dtype=wire).reshape(dims).copy()
    if tensor.dtype == pb.DATA_TYPE_BOOL:
        array = array != 0
    else:
        array = array.astype(wire.newbyteorder("="), copy=False)
    if finite and array.dtype.kind == "f" and not np.isfinite(array).all():
        bad = int(np.flatnonzero(~np.isfinite(array.reshape(-1)))[0])
        raise CodecError(field, f"contains NaN or inf (first at flat index {bad})", "NON_FINITE")
    return array


def encode_transform(matrix: np.ndarray) -> pb.Transform:
    """Encode a (4, 4) homogeneous matrix as a Transform (16 row-major doubles)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise ValueError(f"transform must be (4, 4), got {matrix.shape}")
    return pb.Transform(matrix=matrix.reshape(-1).tolist())


def decode_transform(transform: pb.Transform, field: str) -> np.ndarray:
    """Decode a Transform into a (4, 4) float64 array (structure only; rigidity is checked elsewhere)."""
    if len(transform.matrix) != 16:
        raise CodecError(field, f"matrix has {len(transform.matrix)} values, expected 16 (row-major 4x4)", "BAD_SHAPE")
    matrix = np.array(transform.matrix, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(matrix).all():
        raise CodecError(field, "matrix contains NaN or inf", "NON_FINITE")
    return matrix


def encode_vector(vector: np.ndarray) -> pb.Vector3:
    """Encode a (3,) vector."""
    x, y, z = (float(v) for v in np.asarray(vector, dtype=np.float64).reshape(3))
    return pb.Vector3(x=x, y=y, z=z)


def decode_vector(vector: pb.Vector3) -> np.ndarray:
    """Decode a Vector3 into a (3,) float64 array."""
    return np.array([vector.x, vector.y, vector.z], dtype=np.float64)


def encode_mesh(vertices: np.ndarray, triangles: np.ndarray) -> pb.Mesh:
    """A Mesh from vertices (V, 3) in metres and triangles (F, 3) of vertex indices."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh needs vertices (V, 3) and triangles (F, 3), got {v.shape} and {f.shape}")
    if f.size and f.min() < 0:
        raise ValueError("triangle indices must be >= 0")
    return pb.Mesh(vertices=v.ravel().tolist(), triangles=f.astype(np.int64).ravel().tolist())


def decode_mesh(mesh: pb.Mesh, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64 m, triangles (F, 3) int64) of a Mesh; raises CodecError naming `field`."""
    if len(mesh.vertices) % 3:
        raise CodecError(f"{field}.vertices", f"{len(mesh.vertices)} values is not a multiple of 3", "BAD_SHAPE")
    if len(mesh.triangles) % 3:
        raise CodecError(f"{field}.triangles", f"{len(mesh.triangles)} indices is not a multiple of 3", "BAD_SHAPE")
    vertices = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
    return vertices, triangles


GRIPPER_FIELDS = (
    "finger_depth",
    "min_width",
    "max_width",
    "finger_width",
    "finger_thickness",
    "palm_width",
    "palm_depth",
    "palm_height",
)
"""GripperSpec's geometric fields, in metres, in proto field order."""
