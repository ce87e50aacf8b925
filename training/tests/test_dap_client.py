"""The Python client (clients/python, dap_client) against the real dap-server on loopback (built
by cargo for this checkout): the committed stubs match the proto, the package installs from its
path and plans, mutual TLS and the bearer token (from arguments and from dap-cli's DAP_CLI_*
variables) and their refusals, grpc.reflection.v1alpha through grpcio-reflection, PlanStream
sessions against unary plans, a refused tick, and the observation builders."""
import datetime
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys

import grpc
import numpy as np
import pytest

from conftest import ROOT
from dap_client import ConfigError, Planner, PlannerError, SessionClosed, TickError, observations, pb
from dap_train.eval.closed_loop.planners import start_server

MODEL = ROOT / "models" / "dap-fixture"
TOKEN = "py-s3cret-token"
DT = 0.5


# -- the server and its requests ----------------------------------------------------------------


@pytest.fixture(scope="module")
def plain(server_bin):
    p, addr = start_server(MODEL, server_bin)
    try:
        yield addr
    finally:
        p.kill()
        p.wait()


def odom_pose(k: int):
    """Frame k of a drive along an arc, in an odometry frame that is not the ego frame."""
    r, v = 120.0, 12.0
    th = v * k * DT / r
    x, y = r * math.sin(th), r * (1.0 - math.cos(th))
    c, s = math.cos(0.7), math.sin(0.7)
    return 100.0 + c * x - s * y, -50.0 + s * x + c * y, 0.7 + th


def raster(info, k: int) -> np.ndarray:
    """A raster of the model's shape that differs from frame to frame: a lane band and a box."""
    r = info.raster
    a = np.zeros((len(r.channels), r.height, r.width), np.uint8)
    a[0, :, r.width // 2 - 3:r.width // 2 + 3] = 255
    a[-1, (3 * k) % r.height:(3 * k) % r.height + 4, r.width // 2 - 2:r.width // 2 + 2] = 255
    return a


def unary_request(info, k: int, **extra):
    """Frames k-H+1 … k, in the ego frame of frame k (what a unary Plan expects)."""
    H = info.history_steps
    x0, y0, yaw0 = odom_pose(k)
    c, s = math.cos(yaw0), math.sin(yaw0)
    egos = []
    for j in range(k + 1 - H, k + 1):
        x, y, yaw = odom_pose(j)
        dx, dy = x - x0, y - y0
        egos.append(observations.ego_state(c * dx + s * dy, -s * dx + c * dy, yaw - yaw0, (j - k) * DT, 12.0))
    bevs = [observations.bev_raster(raster(info, j)) for j in range(k + 1 - H, k + 1)]
    return pb.PlanRequest(scene_id="py-client", command=2, ego_history=egos, bev_history=bevs, **extra)


def tick_request(info, k: int, **extra):
    """Tick k of a session: frames 0 … H-1 at k = H-1, then frame k alone; odometry frame."""
    H = info.history_steps
    frames = range(H) if k == H - 1 else [k]
    egos = [observations.ego_state(*odom_pose(j), j * DT, 12.0) for j in frames]
    bevs = [observations.bev_raster(raster(info, j)) for j in frames]
    return pb.PlanRequest(scene_id="py-client", command=2, ego_history=egos, bev_history=bevs, **extra)


def key(resp):
    t = resp.trajectory
    return list(t.action_tokens), [list(f.tokens) for f in resp.bev_forecast], \
        [(p.pose.x, p.pose.y, p.pose.yaw) for p in t.points]


def assert_same_plan(a, b, what: str):
    ka, kb = key(a), key(b)
    assert ka[0] == kb[0], f"{what}: action tokens"
    assert ka[1] == kb[1], f"{what}: BEV tokens"
    assert len(ka[2]) == len(kb[2]) > 0, what
    for p, q in zip(ka[2], kb[2]):
        assert max(abs(u - v) for u, v in zip(p, q)) < 1e-9, f"{what}: poses {p} {q}"


# -- PKI (cryptography): a CA, a server certificate for localhost / 127.0.0.1, a client one ------


def pki(d):
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def cert(cn, key, issuer, issuer_key, ca=False, san=None, usage=None):
        b = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
             .issuer_name(issuer).public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if san:
            b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
        if usage:
            b = b.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        return b.sign(issuer_key, hashes.SHA256())

    def write(name, data):
        (d / name).write_bytes(data)
        return d / name

    pem = lambda c: c.public_bytes(serialization.Encoding.PEM)
    key_pem = lambda k: k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                        serialization.NoEncryption())
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "dap test CA")])
    ca = cert("dap test CA", ca_key, ca_name, ca_key, ca=True)
    files = {"ca": write("ca.pem", pem(ca))}
    for who, san, usage in (("server", [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))],
                             ExtendedKeyUsageOID.SERVER_AUTH),
                            ("client", [x509.DNSName("dap-client")], ExtendedKeyUsageOID.CLIENT_AUTH)):
        k = ec.generate_private_key(ec.SECP256R1())
        files[who] = write(f"{who}.pem", pem(cert(f"dap {who}", k, ca_name, ca_key, san=san, usage=usage)))
        files[f"{who}_key"] = write(f"{who}.key", key_pem(k))
    files["token"] = write("token", f"  {TOKEN}\n".encode())
    return files


@pytest.fixture(scope="module")
def secure(server_bin, tmp_path_factory):
    """A server with mutual TLS (clients signed by the CA) and the bearer token."""
    d = tmp_path_factory.mktemp("pki")
    f = pki(d)
    cfg = d / "dap.toml"
    cfg.write_text(f"[tls]\ncert = {json.dumps(str(f['server']))}\nkey = {json.dumps(str(f['server_key']))}\n"
                   f"client_ca = {json.dumps(str(f['ca']))}\n[auth]\ntoken_file = {json.dumps(str(f['token']))}\n")
    full = dict(ca=f["ca"], cert=f["client"], key=f["client_key"], token_file=f["token"], server_name="localhost",
                env=False)
    p, addr = start_server(MODEL, server_bin, args=("--config", cfg), connect=full)
    try:
        yield addr, f, full
    finally:
        p.kill()
        p.wait()


# -- the tests ------------------------------------------------------------------------------------


def test_committed_stubs_match_the_proto():
    spec = importlib.util.spec_from_file_location("dap_client_generate", ROOT / "clients" / "python" / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    texts = gen.generate()
    assert set(texts) == {"planner_pb2.py", "planner_pb2_grpc.py"}
    assert "from . import planner_pb2 as" in texts["planner_pb2_grpc.py"]
    assert gen.stale() == [], "clients/python/dap_client/pb is stale: run python clients/python/generate.py"


INSTALLED = r"""
import json, sys
import numpy as np
import dap_client
from dap_client import Planner, observations as o
with Planner(sys.argv[1], env=False) as p:
    info = p.model_info()
    H = info.history_steps
    egos = [o.ego_state(12.0 * DT, 0.0, 0.0, DT, 12.0) for DT in [0.5 * (i - H + 1) for i in range(H)]]
    r = info.raster
    bevs = [o.bev_raster(np.zeros((len(r.channels), r.height, r.width), np.uint8)) for _ in range(H)]
    resp = p.plan(scene_id="installed", command=2, ego_history=egos, bev_history=bevs)
print(json.dumps({"file": dap_client.__file__, "model": info.name, "tokens": list(resp.trajectory.action_tokens),
                  "points": len(resp.trajectory.points), "horizon": info.horizon_steps}))
"""


def test_the_package_installs_from_its_path_and_plans(plain, tmp_path):
    # From a copy of clients/python: setuptools builds in the source tree (build/, *.egg-info).
    src, site = tmp_path / "src", tmp_path / "site"
    shutil.copytree(ROOT / "clients" / "python", src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                        "--target", str(site), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (site / "dap_client" / "pb" / "planner_pb2_grpc.py").is_file()
    # Outside the checkout, with only the installed copy on the path (grpc, numpy: the venv's).
    env = {k: v for k, v in os.environ.items() if not k.startswith("DAP_CLI_")}
    env["PYTHONPATH"] = str(site)
    r = subprocess.run([sys.executable, "-c", INSTALLED, plain], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["file"].startswith(str(site)), got["file"]
    assert got["model"] == "dap-fixture" and got["points"] == got["horizon"] > 0
    assert len(got["tokens"]) == got["horizon"]


def test_mutual_tls_and_the_token_from_arguments_and_the_environment(secure, monkeypatch):
    addr, f, full = secure
    with Planner(addr, **full) as p:
        info = p.model_info()
        assert info.name == "dap-fixture"
        by_args = p.plan(unary_request(info, info.history_steps + 2))
        assert len(by_args.trajectory.points) == info.horizon_steps
    # The same from dap-cli's variables (the server name: the CA names localhost and 127.0.0.1).
    for name, var in (("ca", "DAP_CLI_TLS_CA"), ("cert", "DAP_CLI_TLS_CERT"), ("key", "DAP_CLI_TLS_KEY"),
                      ("token_file", "DAP_CLI_TOKEN_FILE")):
        monkeypatch.setenv(var, str(full[name]))
    monkeypatch.setenv("DAP_CLI_TLS_DOMAIN", "localhost")
    with Planner(addr) as p:
        assert p.tls and p.mtls and p.has_token
        assert_same_plan(p.plan(unary_request(info, info.history_steps + 2)), by_args, "from the environment")
    # An argument wins over its variable: a token given here replaces the file's.
    with Planner(addr, token="wrong-token") as p, pytest.raises(PlannerError) as e:
        p.model_info()
    assert e.value.code == grpc.StatusCode.UNAUTHENTICATED and "refused the bearer token" in str(e.value)


def test_refusals_without_the_token_the_client_certificate_or_the_ca(secure, tmp_path):
    addr, f, full = secure
    no_token = {k: v for k, v in full.items() if k != "token_file"}
    with Planner(addr, **no_token) as p, pytest.raises(PlannerError) as e:
        p.model_info()
    assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
    assert "needs a bearer token" in str(e.value) and "DAP_CLI_TOKEN_FILE" in str(e.value)

    no_cert = {k: v for k, v in full.items() if k not in ("cert", "key")}
    with Planner(addr, **no_cert) as p, pytest.raises(PlannerError) as e:
        p.model_info(timeout=5.0)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE
    assert "mutual TLS" in str(e.value) and "not given" in str(e.value)

    # TLS without the CA is refused before anything is sent (the CA is the only trust root).
    no_ca = {k: v for k, v in full.items() if k != "ca"}
    with pytest.raises(ConfigError, match=r"TLS needs ca \(DAP_CLI_TLS_CA\)"):
        Planner(addr, **no_ca)
    # Plaintext against the TLS port: no connection, and the hint says TLS.
    with Planner(addr, env=False, token_file=f["token"]) as p, pytest.raises(PlannerError) as e:
        p.model_info(timeout=5.0)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE and "does it serve TLS" in str(e.value)

    # The files: named in the errors.
    empty = tmp_path / "empty-token"
    empty.write_text(" \n")
    with pytest.raises(ConfigError, match="empty-token: empty"):
        Planner(addr, **{**full, "token_file": empty})
    with pytest.raises(ConfigError, match="printable ASCII without spaces"):
        Planner(addr, env=False, token="two words")
    with pytest.raises(ConfigError, match=r"ca .*token: no PEM BEGIN CERTIFICATE"):
        Planner(addr, **{**full, "ca": f["token"]})
    with pytest.raises(ConfigError, match="cert and key go together"):
        Planner(addr, **{k: v for k, v in full.items() if k != "key"})
    with pytest.raises(ConfigError, match="cannot read"):
        Planner(addr, **{**full, "ca": tmp_path / "missing.pem"})


def test_reflection_v1alpha_lists_the_planner_with_the_token(secure):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    addr, f, full = secure
    list_services = reflection_pb2.ServerReflectionRequest(list_services="")
    with Planner(addr, **full) as p:
        db = ProtoReflectionDescriptorDatabase(p.channel)
        services = db.get_services()
        assert "dap.v1.Planner" in services and "grpc.health.v1.Health" in services, services
        fd = db.FindFileContainingSymbol("dap.v1.Planner")
        assert fd.name == "dap/v1/planner.proto" and fd.package == "dap.v1"
        assert [m.name for m in fd.service[0].method] == ["Plan", "GetModelInfo", "PlanStream"]
    with Planner(addr, **{k: v for k, v in full.items() if k != "token_file"}) as p:
        stub = reflection_pb2_grpc.ServerReflectionStub(p.channel)
        with pytest.raises(grpc.RpcError) as e:
            list(stub.ServerReflectionInfo(iter([list_services]), timeout=10.0))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_a_session_gives_the_plans_of_unary_calls(plain):
    extra = dict(return_bev_forecast=True, sampling=pb.SamplingOptions(temperature=0.7, seed=42))
    with Planner(plain, env=False) as p:
        info = p.model_info()
        H = info.history_steps
        ticks = range(H - 1, H + 7)
        unary = [p.plan(unary_request(info, k, **extra)) for k in ticks]
        with p.session() as s:
            for k, u in zip(ticks, unary):
                resp = s.tick(tick_request(info, k, **extra))
                assert not resp.HasField("error")
                assert resp.timing.frames_encoded == (H if k == H - 1 else 1), k
                assert_same_plan(resp, u, f"tick {k}")
            assert s.ticks == len(unary)
        assert s.closed
        with pytest.raises(SessionClosed):
            s.tick(tick_request(info, H + 7))


def test_a_refused_tick(plain):
    """A tick with a raster of the wrong size. The server answers it in band (TickError, the
    session goes on) where it implements PlanResponse.error, or else ends the stream with
    INVALID_ARGUMENT; either way the error names the field and carries the code."""
    with Planner(plain, env=False) as p:
        info = p.model_info()
        H = info.history_steps
        with p.session() as s:
            s.tick(tick_request(info, H - 1))
            bad = tick_request(info, H)
            bad.bev_history[0].data = bad.bev_history[0].data[:-1]
            with pytest.raises(PlannerError) as e:
                s.tick(bad)
            assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
            assert "bev_history" in (e.value.field or e.value.message), str(e.value)
            if isinstance(e.value, TickError):
                # In band: the session is open, with its history as before the refused tick.
                assert not s.closed and e.value.response.HasField("error")
                resp = s.tick(tick_request(info, H))
                assert_same_plan(resp, p.plan(unary_request(info, H)), "the tick after a refused one")
                assert s.tick(bad, check=False).error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
            else:
                assert s.closed
                with pytest.raises(SessionClosed):
                    s.tick(tick_request(info, H))
        # The connection serves on.
        assert p.model_info().name == "dap-fixture"


def test_observation_builders_take_lists_and_arrays():
    boxes = [[10.0, 3.5, 0.1, 4.8, 1.9], [-12.0, 0.0, 0.0, 5.0, 2.0]]
    from_lists = observations.agents(boxes, [8.0, 0.0], ["vehicle", "obstacle"])
    from_arrays = observations.agents(np.array(boxes), np.array([8.0, 0.0]),
                                      [pb.AGENT_CLASS_VEHICLE, pb.AGENT_CLASS_OBSTACLE])
    assert from_lists == from_arrays
    a = from_lists[0]
    assert (a.x, a.y, a.yaw, a.length, a.width, a.speed) == (10.0, 3.5, 0.1, 4.8, 1.9, 8.0)
    assert getattr(from_lists[1], "class") == pb.AGENT_CLASS_OBSTACLE
    assert observations.agents(np.zeros((0, 5))) == []

    line = np.stack([np.linspace(-20, 60, 5), np.full(5, 3.5)], 1)
    ls = observations.lanes([line, line - [0, 3.5]], 3.5, left=["continuous", "striped"], right="none")
    assert [(len(x.centerline), x.width_m, x.left_boundary, x.right_boundary) for x in ls] == [
        (5, 3.5, pb.LANE_BOUNDARY_CONTINUOUS, pb.LANE_BOUNDARY_NONE), (5, 3.5, pb.LANE_BOUNDARY_STRIPED,
                                                                      pb.LANE_BOUNDARY_NONE)]
    assert ls[1].centerline[2] == pb.Point2(x=20.0, y=0.0)
    one = observations.lane(line.tolist(), 3.0, left_line=line + [0, 1.5])
    assert len(one.left_line) == 5 and not one.right_line
    sc = observations.scene(boxes, [8.0, 0.0], lanes=ls)
    assert len(sc.agents) == 2 and len(sc.lanes) == 2 and pb.SceneObservation.FromString(sc.SerializeToString()) == sc
    req = pb.PlanRequest(observations=[sc], ego_size=pb.VehicleSize(length_m=4.8, width_m=1.9))
    assert req.observations[0].agents[1].x == -12.0

    for call, match in ((lambda: observations.agents([[1, 2, 3, 4]]), r"boxes\[0\]: expected 5 numbers"),
                        (lambda: observations.agents(boxes, [1.0]), "speeds: expected 2 values"),
                        (lambda: observations.agents([[0, 0, 0, 0, 2]]), r"boxes\[0\]: length and width must be > 0"),
                        (lambda: observations.agents(boxes, [-1.0, 0.0]), r"speeds\[0\]: must be >= 0"),
                        (lambda: observations.agents([[0, 0, float("nan"), 4, 2]]), r"boxes\[0\]\[2\]: expected a finite"),
                        (lambda: observations.agents(boxes, classes="truck"), r"classes\[0\]: 'truck' is not one of"),
                        (lambda: observations.lane([[0, 0]], 3.5), "centerline: expected at least 2 points"),
                        (lambda: observations.lane(line, 0.0), "width: must be > 0"),
                        (lambda: observations.lanes([line], 3.5, left="dotted"), r"lanes\[0\]\.left: 'dotted'"),
                        (lambda: observations.bev_raster(np.zeros((2, 3), np.uint8)), r"\[C, H, W\]"),
                        (lambda: observations.bev_raster(np.zeros((1, 2, 3), np.float32)), "dtype uint8")):
        with pytest.raises(ValueError, match=match):
            call()
    r = observations.bev_raster(np.arange(24, dtype=np.uint8).reshape(2, 3, 4)[:, :, ::-1])
    assert (r.channels, r.height, r.width) == (2, 3, 4) and r.data[:4] == bytes([3, 2, 1, 0])


def test_the_closed_loop_adapter_passes_tls_and_the_token_through(secure):
    from dap_train.config import RasterSpec
    from dap_train.eval.closed_loop import harness
    from dap_train.eval.closed_loop.planners import DapServer, connect_options, model_info
    from dap_train.eval.closed_loop.sim import run_episode

    addr, f, full = secure
    a = harness.parse(["--planner", "dap", "--server", addr, "--tls-ca", str(f["ca"]), "--tls-domain", "localhost",
                       "--tls-cert", str(f["client"]), "--tls-key", str(f["client_key"]), "--token-file", str(f["token"])])
    connect = connect_options(a)
    assert connect == {"ca": str(f["ca"]), "server_name": "localhost", "cert": str(f["client"]),
                       "key": str(f["client_key"]), "token_file": str(f["token"])}
    connect["env"] = False
    assert model_info(addr, connect=connect)["name"] == "dap-fixture"
    p = DapServer(addr, label="dap-mtls", connect=connect)
    try:
        rec = run_episode(p, "merge", 30_000_001, RasterSpec(), max_seconds=1.0, reference_progress_m=30.0)
    finally:
        p.close()
    assert rec["plans"] == 2 and math.isfinite(rec["pdms"]), rec
    with pytest.raises(PlannerError) as e:
        DapServer(addr, connect={k: v for k, v in connect.items() if k != "token_file"})
    assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
