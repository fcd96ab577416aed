"""Serve a π0 / π0.5 policy (with per-session TempoFit memory) to stock openpi clients.

    python scripts/serve_policy.py                                   # the bundled small policy
    python scripts/serve_policy.py --checkpoint ckpt/pi05_libero --config pi05_libero \
        --tokenizer paligemma_tokenizer.model --norm-stats assets/libero/norm_stats.json \
        --tempofit.capacity 8 --max-sessions 8 --port 8000

Clients: ``openpi_client.websocket_client_policy.WebsocketClientPolicy(host, port)``; episode
boundaries via the ``reset`` / ``episode_id`` observation keys (tempofit_jax/serving/README.md).
Health: ``curl http://host:port/healthz``.
"""

from __future__ import annotations

import asyncio
import logging

import tyro

from tempofit_jax.serving.launch import ServeArgs, make_server


def main(args: ServeArgs) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    server = make_server(args)
    logging.info("compiled; %d session slots, window %.1f ms", args.max_sessions, args.window_ms)
    asyncio.run(server.serve(args.host, args.port))


if __name__ == "__main__":
    main(tyro.cli(ServeArgs))
