"""dap_client: the Python client of the DAP planner server (proto/dap/v1/planner.proto).

    from dap_client import Planner
    with Planner("127.0.0.1:50051", ca="ca.pem", token_file="token") as p:
        info = p.model_info()
        resp = p.plan(request)
        with p.session() as s:
            resp = s.tick(first_request)
"""
from . import observations
from .client import ENV, Planner, Session, build_request
from .errors import ConfigError, PlannerError, SessionClosed, TickError, status_code
from .pb import planner_pb2 as pb
from .pb import planner_pb2_grpc as pb_grpc

__version__ = "0.1.0"
__all__ = ["ENV", "ConfigError", "Planner", "PlannerError", "Session", "SessionClosed", "TickError", "build_request",
           "observations", "pb", "pb_grpc", "status_code"]
