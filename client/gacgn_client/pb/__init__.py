"""Generated protobuf and gRPC stubs of gacgn.v1 (see scripts/gen_proto.py)."""
