#!/usr/bin/env python3
"""Print the coordinator's run statistics (Coordinator.GetStats) as JSON.

Usage:
  pip install grpcio grpcio-tools
  python deploy/clients/get_stats.py --addr HOST:PORT [--token TOKEN] [--timeout S]

The Python stubs are generated at run time, into a temp dir, from the repo's proto files
(proto/proto/tpsp/v1/*.proto) with grpc_tools.protoc, so they always match this checkout.
--addr defaults to the coordinator's default listen address 127.0.0.1:50061 and also accepts
http://HOST:PORT, as the Rust roles' --coordinator flag does. The coordinator serves plaintext
gRPC. GetStats needs no token; with --token (or TPSP_TOKEN set) the call carries
`authorization: Bearer <token>`, as the Rust clients send it. JSON follows the proto3 mapping
(snake_case field names here; 64-bit integers are printed as strings).
Exit status: 0 on success, 1 if stub generation fails, 2 if the RPC fails.
"""
import argparse
import os
import sys
import tempfile

import grpc
from google.protobuf import json_format
from grpc_tools import protoc

PROTO_ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "proto", "proto")
PROTO_FILES = ["tpsp/v1/coordinator.proto"]


def load_stubs(out_dir):
    rc = protoc.main(["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"--python_out={out_dir}",
                      f"--grpc_python_out={out_dir}", *PROTO_FILES])
    if rc != 0:
        sys.exit(f"get_stats: grpc_tools.protoc failed (rc {rc}) on {PROTO_FILES} under {PROTO_ROOT}")
    sys.path.insert(0, out_dir)
    from tpsp.v1 import coordinator_pb2, coordinator_pb2_grpc
    return coordinator_pb2, coordinator_pb2_grpc


def to_json(msg):
    try:  # protobuf >= 5.26
        return json_format.MessageToJson(msg, preserving_proto_field_name=True,
                                         always_print_fields_with_no_presence=True)
    except TypeError:  # older protobuf
        return json_format.MessageToJson(msg, preserving_proto_field_name=True,
                                         including_default_value_fields=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--addr", default="127.0.0.1:50061", help="coordinator HOST:PORT (default %(default)s)")
    ap.add_argument("--token", default=os.environ.get("TPSP_TOKEN", ""),
                    help="bearer token (default $TPSP_TOKEN; GetStats itself needs none)")
    ap.add_argument("--timeout", type=float, default=5.0, help="RPC deadline in seconds (default %(default)s)")
    args = ap.parse_args()
    addr = args.addr.removeprefix("http://")
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else None
    with tempfile.TemporaryDirectory(prefix="tpsp_stubs_") as out_dir:
        pb2, pb2_grpc = load_stubs(out_dir)
        with grpc.insecure_channel(addr) as channel:
            stub = pb2_grpc.CoordinatorStub(channel)
            try:
                stats = stub.GetStats(pb2.GetStatsRequest(), timeout=args.timeout, metadata=metadata)
            except grpc.RpcError as e:
                print(f"get_stats: GetStats on {addr} failed: {e.code().name}: {e.details()}", file=sys.stderr)
                sys.exit(2)
        print(to_json(stats))


if __name__ == "__main__":
    main()
