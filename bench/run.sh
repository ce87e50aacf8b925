#!/usr/bin/env bash
# The benchmark harness: every figure of docs/PERFORMANCE.md, measured side by side in one run.
#   bench/run.sh [OUT_DIR]      (default bench/out; takes a few minutes)
# It measures the fp32 GEMM peak (2048³ MatMul in ONNX Runtime, 2 threads), PyTorch eager
# generate at batch 1, then the Rust server: 1 and 32 closed-loop clients, and Poisson arrivals
# at 70% of the 32-client throughput with continuous and with wave-by-wave batching, the same
# closed-loop clients on the int8 planner right after fp32's (when the model ships planner.int8.onnx;
# then bench/precision_forms.py, the two graphs call by call), and the
# reference Python server (bench/python_server.py) at 32 clients on the same model directory,
# then the planner graph's two forms at batch 1 (bench/graph_forms.py). The CPU's flags
# (AVX-512, VNNI, AMX) go with the results.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-bench/out}
mkdir -p "$out"
eval "$(scripts/bootstrap.sh all)"
cargo build --release --locked --bins >&2
py="$DAP_VENV/bin/python"
cli=target/release/dap-cli
scenes=tests/fixtures/parity.json
. bench/serve.sh

model=${DAP_BENCH_MODEL:-models/dap-small}
"$py" -c "import json,re; f=set(open('/proc/cpuinfo').read().split('flags')[1].split(chr(10))[0].split()); m=re.search(r'model name\s*:\s*(.*)', open('/proc/cpuinfo').read()); print(json.dumps({'model': m.group(1) if m else '', 'flags': sorted(f & {'avx2','avx512f','avx512_vnni','avx_vnni','amx_tile','amx_bf16','amx_int8'})}))" > "$out/cpu.json"
"$py" bench/gemm_peak.py --threads 2 > "$out/gemm.json"
"$py" bench/torch_eager.py --threads 2 > "$out/torch_eager.json"

serve() {  # serve MODE [PRECISION]: starts dap-server in that batching mode on port 0, waits until
  # SERVING; $url is its address
  printf 'precision = "%s"\n[scheduler]\nbatching = "%s"\nmax_batch_size = 32\nmax_inflight_rows = 64\nmax_queue_size = 1024\n' "${2:-fp32}" "$1" > "$out/$1.toml"
  rm -f "$out/ready.json"
  target/release/dap-server --addr 127.0.0.1:0 --metrics-addr 127.0.0.1:0 --ready-file "$out/ready.json" \
    --model-dir "$model" --config "$out/$1.toml" > "$out/server-$1.log" 2>&1 &
  pid=$!
  local addr
  addr=$(ready_addr "$out/ready.json" "$pid" "$out/server-$1.log") || exit 1
  wait_health "$addr" "$out/server-$1.log" || exit 1
  url="http://$addr"
}
stop() { kill "$pid"; wait "$pid" 2>/dev/null || true; }

serve continuous
"$cli" bench --server "$url" --scenes $scenes --requests 100 --concurrency 1 --json "$out/closed1.json"
"$cli" bench --server "$url" --scenes $scenes --requests 320 --concurrency 32 --json "$out/closed32.json"
"$cli" bench --server "$url" --scenes $scenes --requests 384 --concurrency 64 --json "$out/closed64.json"
rate=$("$py" -c "import json;print(round(0.7*json.load(open('$out/closed32.json'))['plans_per_s'],2))")
"$cli" bench --server "$url" --scenes $scenes --requests 300 --rate "$rate" --json "$out/poisson-continuous.json"
flops=$("$cli" info --server "$url" | sed -n 's/.*flops_per_plan: \([0-9.e+]*\).*/\1/p')
stop
# The int8 planner (precision = "int8"), the same clients right after fp32's, when the model ships one.
if grep -q '"planner_int8"' "$model/manifest.json"; then
  serve continuous int8
  "$cli" bench --server "$url" --scenes $scenes --requests 100 --concurrency 1 --json "$out/int8-closed1.json"
  "$cli" bench --server "$url" --scenes $scenes --requests 320 --concurrency 32 --json "$out/int8-closed32.json"
  "$cli" bench --server "$url" --scenes $scenes --requests 384 --concurrency 64 --json "$out/int8-closed64.json"
  stop
  "$py" bench/precision_forms.py --model-dir "$model" > "$out/precision_forms.json"
fi
# Peer (b): the reference Python server (grpcio + onnxruntime), same graphs and scenes.
rm -f "$out/ready-python.json"
"$py" bench/python_server.py --addr 127.0.0.1:0 --ready-file "$out/ready-python.json" --model-dir "$model" \
  > "$out/python-server.log" 2>&1 &
ppid=$!
paddr=$(ready_addr "$out/ready-python.json" "$ppid" "$out/python-server.log") || exit 1
for _ in $(seq 150); do "$cli" plan --server "http://$paddr" --scene "$scenes#0" >/dev/null 2>&1 && break; sleep 0.2; done
"$cli" bench --server "http://$paddr" --scenes $scenes --requests 320 --concurrency 32 --json "$out/python32.json"
kill "$ppid"; wait "$ppid" 2>/dev/null || true

serve wave
"$cli" bench --server "$url" --scenes $scenes --requests 300 --rate "$rate" --json "$out/poisson-wave.json"
stop
# The graph forms at batch 1, same weights: form 1 (concatenating cache, dense MoE) and form 2.
"$py" bench/graph_forms.py --model-dir "$model" --scenes $scenes > "$out/graph_forms.json"
# The MoE layers, sparse (shipped) against dense, call by call at batches 1, 4 and 32.
"$py" bench/moe_forms.py --model-dir "$model" > "$out/moe_forms.json"

"$py" - "$out" "$flops" <<'PY'
import json, os, sys
out, flops = sys.argv[1], float(sys.argv[2])
j = lambda n: json.load(open(f"{out}/{n}.json"))
g, te, c1, c32, pc, pw = j("gemm"), j("torch_eager"), j("closed1"), j("closed32"), j("poisson-continuous"), j("poisson-wave")
py32, c64, gf, cpu, mf = j("python32"), j("closed64"), j("graph_forms"), j("cpu"), j("moe_forms")
sat = max(c32, c64, key=lambda c: c["plans_per_s"])
eff = sat["plans_per_s"] * flops / (g["gflops"] * 1e9)
rows = [
    ("CPU", f"{cpu['model']}; {' '.join(cpu['flags'])}"),
    ("GEMM peak (2048³, 2 threads)", f"{g['gflops']:.1f} GFLOP/s"),
    ("efficiency at saturation (best of 32 and 64 clients): plans/s × flops_per_plan / peak", f"{100 * eff:.1f}% ({sat['plans_per_s']:.1f} plans/s × {flops / 1e6:.0f} MFLOP)"),
    ("throughput 64 clients", f"{c64['plans_per_s']:.1f} plans/s, p99 {c64['latency_ms']['p99']:.0f} ms"),
    ("throughput 32 clients / 1 client", f"{c32['plans_per_s'] / c1['plans_per_s']:.2f}× ({c32['plans_per_s']:.1f} vs {c1['plans_per_s']:.1f} plans/s)"),
    ("32 clients: Rust server / Python reference server, throughput", f"{c32['plans_per_s'] / py32['plans_per_s']:.2f}× ({c32['plans_per_s']:.1f} vs {py32['plans_per_s']:.1f} plans/s)"),
    ("32 clients: Rust server / Python reference server, p99", f"{c32['latency_ms']['p99'] / py32['latency_ms']['p99']:.2f}× ({c32['latency_ms']['p99']:.0f} vs {py32['latency_ms']['p99']:.0f} ms)"),
    ("batch-1 p50: PyTorch eager / Rust server", f"{te['p50_ms'] / c1['latency_ms']['p50']:.2f}× ({te['p50_ms']:.1f} vs {c1['latency_ms']['p50']:.1f} ms)"),
    ("batch 1: everything but ONNX Runtime, share of latency", f"{100 * (1 - c1['runtime_fraction_of_latency']):.1f}%"),
    (f"p99 at Poisson {pc['load'].split()[-2]} req/s: continuous vs wave", f"{pc['latency_ms']['p99']:.1f} vs {pw['latency_ms']['p99']:.1f} ms ({pc['latency_ms']['p99'] / pw['latency_ms']['p99']:.2f}×)"),
    ("batch-1 generate p50 in ONNX Runtime, form 2 / form 1, same weights (bench/graph_forms.py)",
     f"{gf['ratio_new_over_old']['generate_p50']:.2f}× ({gf['form2']['generate_ms']['p50']:.1f} vs {gf['form1']['generate_ms']['p50']:.1f} ms; tokens equal on {gf['same_tokens']})"),
    ("MoE dense / sparse, one call at batch 1, 4, 32 (bench/moe_forms.py)",
     ", ".join(f"{mf['batches'][b]['dense_over_sparse']:.2f}×" for b in ("1", "4", "32"))),
]
int8 = {}
if os.path.exists(f"{out}/int8-closed1.json"):
    i1, i32, i64 = j("int8-closed1"), j("int8-closed32"), j("int8-closed64")
    isat = max(i32, i64, key=lambda c: c["plans_per_s"])
    int8 = {"closed1": i1, "closed32": i32, "closed64": i64}
    rows += [
        ("int8 / fp32, throughput at saturation (best of 32 and 64 clients)", f"{isat['plans_per_s'] / sat['plans_per_s']:.2f}× ({isat['plans_per_s']:.1f} vs {sat['plans_per_s']:.1f} plans/s)"),
        ("int8 / fp32, batch-1 p50", f"{i1['latency_ms']['p50'] / c1['latency_ms']['p50']:.2f}× ({i1['latency_ms']['p50']:.1f} vs {c1['latency_ms']['p50']:.1f} ms)"),
    ]
    if os.path.exists(f"{out}/precision_forms.json"):
        int8["precision_forms"] = j("precision_forms")
print("| figure | measured |\n| --- | --- |")
for k, v in rows:
    print(f"| {k} | {v} |")
json.dump({"cpu": cpu, "gemm": g, "torch_eager": te, "closed1": c1, "closed32": c32, "closed64": c64, "python32": py32,
           "poisson_continuous": pc, "poisson_wave": pw, "graph_forms": gf, "moe_forms": mf, "int8": int8, "flops_per_plan": flops, "efficiency": eff},
          open(f"{out}/results.json", "w"), indent=1)
PY
