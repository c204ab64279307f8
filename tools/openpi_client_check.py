"""Checks by hand that openpi's own client drives `fantasyvln serve` unchanged.

Not part of the default tests (it needs Python and the `openpi-client` package):

    python -m venv /tmp/venv-openpi
    /tmp/venv-openpi/bin/pip install openpi-client typing_extensions 'numpy<2'
    fantasyvln serve --checkpoint RUN/checkpoints/step-N --port 8000 [--api-key K] &
    /tmp/venv-openpi/bin/python tools/openpi_client_check.py --port 8000 [--api-key K]

It connects with `WebsocketClientPolicy(host, port)`, prints the metadata frame, runs a few
steps of one episode (one observation per action, as `eval` does) and checks the replies.
Exit status 0 when every check passed.
"""

import argparse
import sys

import numpy as np
from openpi_client import websocket_client_policy

ACTIONS = {"move_forward", "turn_left", "turn_right", "stop"}


def views(rng, side):
    return {k: rng.integers(0, 256, size=(side, side, 3), dtype=np.uint8) for k in ("left", "front", "right")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--size", type=int, default=366)
    a = ap.parse_args()

    policy = websocket_client_policy.WebsocketClientPolicy(host=a.host, port=a.port, api_key=a.api_key)
    meta = policy.get_server_metadata()
    print("metadata:", {k: meta[k] for k in ("server", "model", "mode", "action_space", "max_actions_per_call")})
    assert meta["protocol"] == "openpi-websocket", meta

    rng = np.random.default_rng(0)
    stops = 0
    for step in range(a.steps):
        obs = {
            "instruction": "Bring the towel from the bathroom to the sofa in the living room",
            "images": views(rng, a.size),
            "reset": step == 0,
            "stop_count": stops,
        }
        r = policy.infer(obs)
        acts = r["actions"]
        assert 1 <= len(acts) <= meta["max_actions_per_call"], r
        assert set(acts) <= ACTIONS, r
        assert {"infer_ms", "queue_ms"} <= set(r["server_timing"]), r
        stops += acts[0] == "stop"
        print(f"step {step}: actions {acts} session {r['session']} model_call {r['model_call']} "
              f"infer {r['server_timing']['infer_ms']:.1f} ms")

    # An error comes back as a text frame, which openpi-client raises; the connection stays.
    try:
        policy.infer({"instruction": "x", "images": {"left": np.zeros((4, 4, 3), np.float32)}})
        print("FAIL: a bad observation was accepted")
        return 1
    except RuntimeError as e:
        print("bad observation refused:", str(e).splitlines()[-1])
    r = policy.infer({"instruction": "Go to the bed", "images": views(rng, a.size), "reset": True})
    assert r["actions"], r
    print("ok: openpi-client drives fantasyvln serve")
    return 0


if __name__ == "__main__":
    sys.exit(main())
