import numpy as np
import pytest
from gacgn_client import codec
from gacgn_client.pb import grasp_planner_pb2 as pb


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8, np.int32, bool])
def test_tensor_round_trip(dtype):
    array = (np.arange(24).reshape(2, 3, 4) % 3).astype(dtype)
    back = codec.decode_tensor(codec.encode_tensor(array), "t")
    assert back.dtype == np.dtype(dtype) and back.shape == array.shape
    np.testing.assert_array_equal(back, array)


def test_tensor_is_little_endian_raw_bytes():
    t = codec.encode_tensor(np.array([1.0], dtype=">f4"))
    assert t.dtype == pb.DATA_TYPE_FLOAT32 and t.data == np.array([1.0], "<f4").tobytes()


def test_byte_length_mismatch_names_field():
    t = codec.encode_tensor(np.zeros((4, 3), np.float32))
    t.data = t.data[:-4]
    with pytest.raises(codec.CodecError) as e:
        codec.decode_tensor(t, "points", shape=(None, 3))
    assert e.value.field == "points" and e.value.reason == "BYTE_LENGTH_MISMATCH"


def test_shape_and_dtype_checks():
    t = codec.encode_tensor(np.zeros((4, 2), np.float32))
    with pytest.raises(codec.CodecError, match=r"does not match \(N, 3\)"):
        codec.decode_tensor(t, "points", shape=(None, 3))
    with pytest.raises(codec.CodecError, match="not allowed"):
        codec.decode_tensor(t, "mask", dtypes=[pb.DATA_TYPE_BOOL])
    with pytest.raises(codec.CodecError, match="negative"):
        codec.decode_tensor(pb.Tensor(dtype=pb.DATA_TYPE_FLOAT32, shape=[-1, 3]), "points")
    with pytest.raises(codec.CodecError, match="not a supported"):
        codec.decode_tensor(pb.Tensor(shape=[1]), "points")


def test_non_finite_rejected_only_when_asked():
    t = codec.encode_tensor(np.array([[0.0, np.nan, 1.0]], np.float32))
    assert np.isnan(codec.decode_tensor(t, "p")).any()
    with pytest.raises(codec.CodecError) as e:
        codec.decode_tensor(t, "points", finite=True)
    assert e.value.reason == "NON_FINITE"


def test_transform_round_trip():
    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 0.3)
    np.testing.assert_array_equal(codec.decode_transform(codec.encode_transform(T), "T"), T)
    with pytest.raises(codec.CodecError, match="16"):
        codec.decode_transform(pb.Transform(matrix=[1.0] * 9), "target_transform")
