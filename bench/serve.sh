# Sourced by the bench scripts: servers on port 0, their addresses read from their ready files,
# so that no port is picked in advance.
#   ready_addr READY_FILE PID LOG   prints the "addr" of READY_FILE once the process PID has
#                                   written it (30 s at most), or fails naming LOG
#   wait_health ADDR LOG            waits (30 s at most) until dap-cli health answers at ADDR
#   free_ports                      prints two ports free a moment ago, for a server binary that
#                                   cannot report the ports it bound (an older build)
ready_addr() {
  local ready=$1 pid=$2 log=$3 addr=""
  for _ in $(seq 300); do
    [ -s "$ready" ] && break
    kill -0 "$pid" 2>/dev/null || { echo "server exited before it was ready (log $log)" >&2; return 1; }
    sleep 0.1
  done
  addr=$(sed -n 's/.*"addr": *"\([^"]*\)".*/\1/p' "$ready" 2>/dev/null || true)
  [ -n "$addr" ] || { echo "server wrote no ready file $ready (log $log)" >&2; return 1; }
  echo "$addr"
}

wait_health() {
  local addr=$1 log=$2
  for _ in $(seq 150); do
    target/release/dap-cli health --server "http://$addr" >/dev/null 2>&1 && return 0
    sleep 0.2
  done
  echo "server at $addr did not report SERVING (log $log)" >&2
  return 1
}

free_ports() {
  python3 -c 'import socket
s = [socket.socket() for _ in range(2)]
for x in s: x.bind(("127.0.0.1", 0))
print(*(x.getsockname()[1] for x in s))'
}
