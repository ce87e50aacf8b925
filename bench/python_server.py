"""Peer (b): a reference Python server, the way one would write it first: grpcio with
onnxruntime's Python API, the same graphs (the planner in form 2, manifest schema_version 2), the
reference decode loop (dap_train.model.decode: H prefill calls, then two calls per step, every
call S = M + 1 positions per row into the fixed-capacity cache, bound in place) and simple
batching: a thread takes up to --max-batch queued requests, waiting --delay-ms for more, and
decodes them in lockstep, one call for all of them. It serves dap.v1.Planner.Plan from the same
proto, greedy only, without post-tuning.

    python bench/python_server.py --addr 127.0.0.1:50061 [--model-dir models/dap-small]
    python bench/python_server.py --addr 127.0.0.1:0 --ready-file F   # F gets {"addr": …} once bound
"""
import argparse
import json
import queue
import sys
import threading
import time
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.config import config_from_manifest  # noqa: E402
from dap_train.eval.closed_loop.planners import load_stubs  # noqa: E402
from dap_train.model.action_tokens import ActionTokenizer  # noqa: E402
from dap_train.model.decode import OrtBackend, Scene, decode  # noqa: E402
from dap_train.model.layout import Layout  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--addr", default="127.0.0.1:50061")
    ap.add_argument("--model-dir", default=str(ROOT / "models/dap-small"))
    ap.add_argument("--max-batch", type=int, default=32)
    ap.add_argument("--delay-ms", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ready-file", type=Path, default=None,
                    help="once listening, write {\"addr\": host:port} here (in one step), e.g. for --addr HOST:0")
    a = ap.parse_args()
    pb, pbg = load_stubs()
    md = Path(a.model_dir)
    try:
        man = json.loads((md / "manifest.json").read_text())
        cfg = config_from_manifest(man)
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{md / 'manifest.json'}: {e}") from e
    if man.get("schema_version") != 2:
        raise SystemExit(f"{md / 'manifest.json'}: schema_version {man.get('schema_version')}; this server needs 2")
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    enc = ort.InferenceSession(str(md / "bev_encoder.onnx"), so)
    backend = OrtBackend(str(md / man["graphs"]["planner"]["file"]), threads=a.threads)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    H, r = cfg.history_steps, cfg.raster
    work: "queue.Queue" = queue.Queue()

    def batcher():
        while True:
            items = [work.get()]
            t_end = time.perf_counter() + a.delay_ms / 1e3
            while len(items) < a.max_batch:
                left = t_end - time.perf_counter()
                if left <= 0:
                    break
                try:
                    items.append(work.get(timeout=left))
                except queue.Empty:
                    break
            try:
                t0 = time.perf_counter()
                scenes = []
                for req, _ in items:
                    bev = np.stack([np.frombuffer(b.data, np.uint8).reshape(b.channels, b.height, b.width)
                                    for b in req.bev_history])
                    poses = np.array([[e.pose.x, e.pose.y, e.pose.yaw] for e in req.ego_history])
                    scenes.append(Scene(req.command, poses, np.array([e.speed for e in req.ego_history]), bev))
                frames = np.stack([s.bev for s in scenes]).astype(np.float32).reshape(-1, r.num_channels, r.height, r.width) / 255.0
                codes = enc.run(None, {"bev": frames})[0].reshape(len(scenes), H, -1)
                t1 = time.perf_counter()
                # The manifest's action rule for the whole batch: this reference server does not
                # read a request's sampling (temperature, action_decode); it is greedy only.
                out = decode(backend, lay, tok, scenes, codes)
                t2 = time.perf_counter()
                for (req, fut), s, d in zip(items, scenes, out):
                    pts = tok.detokenize(d.action_tokens.tolist(), float(s.speeds[-1]))
                    traj = pb.Trajectory(action_tokens=d.action_tokens.tolist(), points=[
                        pb.TrajectoryPoint(t=(i + 1) * cfg.dt_s, pose=pb.Pose2D(x=p["x"], y=p["y"], yaw=p["yaw"]),
                                           speed=p["speed"], curvature=p["curvature"], acceleration=p["acceleration"])
                        for i, p in enumerate(pts)])
                    fut.set_result(pb.PlanResponse(scene_id=req.scene_id, trajectory=traj, raw_trajectory=traj,
                                                   model=man["name"], model_version=man["version"],
                                                   timing=pb.Timing(encode_s=t1 - t0, decode_s=t2 - t1, total_s=t2 - t0,
                                                                    runtime_s=t2 - t0,
                                                                    forward_calls=cfg.history_steps + 2 * cfg.horizon_steps,
                                                                    batch_size=len(items))))
            except Exception as e:  # noqa: BLE001 - every waiting caller gets the error
                for _, fut in items:
                    if not fut.done():
                        fut.set_exception(e)

    threading.Thread(target=batcher, daemon=True).start()

    class Planner(pbg.PlannerServicer):
        def Plan(self, request, context):
            fut: futures.Future = futures.Future()
            work.put((request, fut))
            try:
                return fut.result()
            except Exception as e:  # noqa: BLE001
                context.abort(grpc.StatusCode.INTERNAL, str(e))

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=64))
    pbg.add_PlannerServicer_to_server(Planner(), server)
    port = server.add_insecure_port(a.addr)
    if port == 0:
        raise SystemExit(f"--addr {a.addr}: could not listen there")
    server.start()
    addr = f"{a.addr.rsplit(':', 1)[0]}:{port}"
    if a.ready_file is not None:
        tmp = a.ready_file.with_name(a.ready_file.name + ".tmp")
        tmp.write_text(json.dumps({"addr": addr}))
        tmp.replace(a.ready_file)
    print(f"python reference server on {addr}", flush=True)
    server.wait_for_termination()


if __name__ == "__main__":
    main()
