"""fp32 GEMM peak of this machine as ONNX Runtime sees it: a 2048³ MatMul on N threads."""
import argparse
import json
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper

ap = argparse.ArgumentParser()
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--n", type=int, default=2048)
a = ap.parse_args()
n = a.n
g = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "gemm",
                      [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n]),
                       helper.make_tensor_value_info("B", TensorProto.FLOAT, [n, n])],
                      [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])])
m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)], ir_version=9)
so = ort.SessionOptions()
so.intra_op_num_threads = a.threads
s = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
x = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
s.run(None, {"A": x, "B": x})
times = []
for _ in range(7):
    t = time.perf_counter()
    s.run(None, {"A": x, "B": x})
    times.append(time.perf_counter() - t)
med = float(np.median(times))
print(json.dumps({"gemm_n": n, "threads": a.threads, "seconds_median": med, "gflops": 2 * n ** 3 / med / 1e9}))
