"""The generated messages and service stub of proto/dap/v1/planner.proto (grpc_tools), committed;
`python clients/python/generate.py` regenerates them after a proto change."""
from . import planner_pb2, planner_pb2_grpc

__all__ = ["planner_pb2", "planner_pb2_grpc"]
