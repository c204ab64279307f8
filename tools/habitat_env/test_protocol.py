"""fvln-env v1 driven from Python against `fantasyvln sim serve` (or any server with --url).

    FANTASYVLN_BIN=target/release/fantasyvln python tools/habitat_env/test_protocol.py
    python tools/habitat_env/test_protocol.py --url http://127.0.0.1:8765 --data /data/lhvln-episode.json

Without --url it generates a small embedded dataset, starts `sim serve --port 0` and checks
every message: hello, episodes, start, reset, step, observe (images in openpi's numpy
encoding), distance, expert (followed until it says stop, which must be within 1 m), close,
and the error replies. Needs msgpack and numpy (requirements.txt), not habitat-sim.
"""

import argparse
import http.client
import os
import subprocess
import sys
import tempfile
import urllib.parse

import msgpack

sys.path.insert(0, os.path.dirname(__file__))
import lhvln_rules as R  # noqa: E402


class Client:
    def __init__(self, url):
        u = urllib.parse.urlparse(url)
        self.conn = http.client.HTTPConnection(u.hostname, u.port, timeout=120)  # keep-alive

    def call(self, op, **req):
        body = msgpack.packb(req, use_bin_type=True)
        self.conn.request("POST", f"/v1/{op}", body, {"Content-Type": "application/msgpack"})
        resp = self.conn.getresponse()
        out = msgpack.unpackb(resp.read(), raw=False)
        return resp.status, out

    def ok(self, op, **req):
        status, out = self.call(op, **req)
        assert status == 200 and out["ok"] is True, (op, status, out)
        return out


def check(url, episode=None):
    c = Client(url)
    h = c.ok("hello", v=1, client="test_protocol.py")
    assert h["v"] == 1 and h["sensors"]["views"] == ["left", "front", "right"], h
    assert h["action_space"]["move_forward"] == 0.25, h
    if episode is None:
        eps = c.ok("episodes", split="all", step_tasks=False)["episodes"]
        assert eps, "no episodes"
        episode = eps[0]
    start = episode.get("start") or c.ok("start", episode=episode, seed=0)["pose"]
    r = c.ok("reset", episode=episode, start=start)
    env = r["env"]
    assert r["pose"]["yaw_deg"] == start["yaw_deg"], r
    o = c.ok("observe", env=env)
    front = R.ndarray_from_msg(o["views"]["front"])
    assert front.shape == (h["sensors"]["size"], h["sensors"]["size"], 3) and front.dtype.str == "|u1"
    p = c.ok("step", env=env, action="turn_left")["pose"]
    assert R.wrap_yaw(start["yaw_deg"] + 30) == p["yaw_deg"], (start, p)
    c.ok("step", env=env, action="turn_right")
    # Follow the expert through every stage: each ends within the success radius.
    steps = 0
    for stage in range(len(episode["targets"])):
        while steps < h["max_steps"]:
            a = c.ok("expert", env=env, stage=stage)["action"]
            if a == "stop":
                break
            c.ok("step", env=env, action=a)
            steps += 1
        d = c.ok("distance", env=env, stage=stage)["distance"]
        assert R.is_success(d), f"stage {stage}: the expert stopped {d:.2f} m away"
    # Errors: {ok: false, error, message}, and the server goes on.
    status, e = c.call("step", env=env, action="stop")
    assert status == 400 and e["ok"] is False and e["error"] == "bad_request", e
    status, e = c.call("fly")
    assert status == 404 and e["error"] == "unknown_op", e
    c.ok("close", env=env)
    status, e = c.call("observe", env=env)
    assert status == 404 and e["error"] == "unknown_env" and "unknown" in e["message"], e
    print(f"ok: fvln-env v1 at {url} ({h['simulator']}), {steps} expert steps over {len(episode['targets'])} stages")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", help="a running fvln-env v1 server (default: start fantasyvln sim serve)")
    a = ap.parse_args()
    if a.url:
        return check(a.url)
    exe = os.environ.get("FANTASYVLN_BIN", "fantasyvln")
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "sim")
        subprocess.run([exe, "sim", "gen", "--out", data, "--scenes", "1", "--tasks-per-scene", "1",
                        "--size", "64"], check=True, stdout=subprocess.DEVNULL)
        srv = subprocess.Popen([exe, "sim", "serve", "--data", data, "--port", "0"],
                               stdout=subprocess.PIPE, text=True)
        try:
            line = srv.stdout.readline()
            url = next(w for w in line.split() if w.startswith("http://"))
            check(url)
        finally:
            srv.terminate()
            srv.wait(timeout=30)


if __name__ == "__main__":
    main()
