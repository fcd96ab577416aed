"""Policy server for stock openpi clients, with per-session TempoFit memory.

Modules (one job each):
  codec      openpi's msgpack-numpy wire format
  spec       robot-side key layout (LIBERO / ALOHA presets), model-side shapes, control keys
  inputs     observation dict -> validated model input row (clear errors)
  normalize  openpi norm_stats.json (z-score / quantile) for state in, actions out
  outputs    action chunk -> client action dict
  engine     the batched PolicyState (one row per session) and the one compiled step
  batcher    micro-batching window over concurrent sessions
  sessions   per-connection sessions, slots, episode boundaries
  server     websocket server (+ /healthz), ServerThread for tests and benchmarks
"""
