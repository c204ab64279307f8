"""fvln-env v1 over habitat-sim with LH-VLN's semantics, for `fantasyvln eval --env`.

    python tools/habitat_env/server.py --scenes /data/hm3d --port 8765
    fantasyvln eval --data /data/lhvln --env http://127.0.0.1:8765 --agent fantasyvln \
        --checkpoint RUN/checkpoints/step-N --random-start --out results.jsonl

The protocol is documented in the Rust crate (`lhvln::remote`): POST /v1/<op> with a msgpack
map, reply a msgpack map with `ok`. This server keeps one habitat_sim.Simulator per scene
across episodes (LH-VLN builds one per episode; the seeded start is recomputed per episode the
way LH-VLN computes it, see `official_start`), renders the three RGB cameras at 512x512 and
applies LH-VLN's display step (contrast 1.5, resize to 366x366). `start` returns LH-VLN's
start pose whatever the seed; the Rust loop then takes the silent `move_forward` and keeps the
stages, successes and the 500-step budget.

Needs habitat-sim (conda; see README.md beside this file); the bookkeeping it relies on is in
lhvln_rules.py and is unit-tested without habitat-sim.
"""

import argparse
import itertools
import math
import os
import sys
import threading
import traceback
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import msgpack
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import lhvln_rules as R  # noqa: E402

MAX_BODY = 64 << 20


def scene_paths(root, scene):
    """LH-VLN's layout: <root>/{train,val}/<scene>/<hash>.basis.glb (train if scene[2] < 8)."""
    split = "train/" if int(scene[2]) < 8 else "val/"
    d = os.path.join(root, split, scene)
    glb = [f for f in os.listdir(d) if f.endswith(".basis.glb")]
    if not glb:
        raise FileNotFoundError(f"no *.basis.glb in {d}")
    return os.path.join(d, glb[0]), os.path.join(root, "hm3d_annotated_basis.scene_dataset_config.json")


class SceneSim:
    """One habitat_sim.Simulator for one scene and robot."""

    def __init__(self, root, scene, robot, gpu):
        import habitat_sim

        self.hs = habitat_sim
        glb, dataset_cfg = scene_paths(root, scene)
        sim_cfg = habitat_sim.SimulatorConfiguration()
        sim_cfg.scene_id = glb
        sim_cfg.scene_dataset_config_file = dataset_cfg
        sim_cfg.enable_physics = False
        sim_cfg.gpu_device_id = gpu
        sim_cfg.random_seed = 0
        sensors = []
        for name, yaw in R.VIEW_YAWS_DEG.items():
            spec = habitat_sim.CameraSensorSpec()
            spec.uuid = f"color_{name}"
            spec.sensor_type = habitat_sim.SensorType.COLOR
            spec.resolution = [R.RENDER_SIDE, R.RENDER_SIDE]
            spec.position = [0.0, R.sensor_height(robot), 0.0]
            spec.orientation = [0.0, math.radians(yaw), 0.0]
            spec.hfov = R.HFOV_DEG
            sensors.append(spec)
        agent_cfg = habitat_sim.agent.AgentConfiguration()  # height/radius: habitat's defaults
        agent_cfg.sensor_specifications = sensors
        agent_cfg.action_space = {
            "move_forward": habitat_sim.agent.ActionSpec(
                "move_forward", habitat_sim.agent.ActuationSpec(amount=R.FORWARD_M)),
            "turn_left": habitat_sim.agent.ActionSpec(
                "turn_left", habitat_sim.agent.ActuationSpec(amount=R.TURN_DEG)),
            "turn_right": habitat_sim.agent.ActionSpec(
                "turn_right", habitat_sim.agent.ActuationSpec(amount=R.TURN_DEG)),
        }
        self.cfg = habitat_sim.Configuration(sim_cfg, [agent_cfg])
        self.sim = habitat_sim.Simulator(self.cfg)
        self.scene = scene
        self.robot = robot
        self.lock = threading.Lock()
        self._first_draw = True

    def official_start(self):
        """LH-VLN's start: re-seed as a fresh Simulator would, then its three draws."""
        pf = self.sim.pathfinder
        pf.seed(0)
        pf.get_random_navigable_point()          # Simulator.__init__ -> initialize_agent
        self.sim.initialize_agent(0)             # SceneSimulator: 2nd draw
        third = pf.get_random_navigable_point()  # 3rd draw
        return R.official_start_position(third)

    def objects(self):
        out = []
        for region in self.sim.semantic_scene.regions:
            for obj in region.objects:
                out.append((obj.category.name(), region.id, obj.aabb.center))
        return out

    def set_pose(self, position, yaw_deg):
        st = self.hs.AgentState()
        st.position = np.asarray(position, dtype=np.float32)
        w, x, y, z = R.yaw_to_quaternion(yaw_deg)
        st.rotation = np.quaternion(w, x, y, z) if hasattr(np, "quaternion") else [x, y, z, w]
        self.sim.get_agent(0).set_state(st)

    def pose(self):
        st = self.sim.get_agent(0).get_state()
        q = st.rotation
        return {"position": [float(v) for v in st.position],
                "yaw_deg": R.quaternion_to_yaw((q.w, q.x, q.y, q.z))}

    def geodesic(self, targets):
        pf = self.sim.pathfinder
        here = self.sim.get_agent(0).get_state().position
        dists = []
        for t in targets:
            path = self.hs.ShortestPath()
            path.requested_start = here
            path.requested_end = pf.snap_point(np.asarray(t, dtype=np.float32))
            dists.append(path.geodesic_distance if pf.find_path(path) else math.inf)
        return R.min_distance(dists)


class Env:
    """One episode: its pose is kept here, set on the scene's simulator before every call."""

    def __init__(self, sim, episode, start):
        self.sim = sim
        self.position = list(start["position"])
        self.yaw = int(start["yaw_deg"])
        objs = sim.objects()
        self.targets = []
        for t in episode["targets"]:
            centers = R.target_centers(objs, t["category"], t["region"])
            if not centers:
                raise ValueError(f"no {t['category']!r} in region {t['region']} of {sim.scene}")
            self.targets.append(centers)

    def enter(self):
        self.sim.set_pose(self.position, self.yaw)

    def leave(self):
        p = self.sim.pose()
        self.position, self.yaw = p["position"], p["yaw_deg"]
        return p


class Host:
    def __init__(self, root, gpu):
        self.root = root
        self.gpu = gpu
        self.sims = {}
        self.envs = {}
        self.ids = itertools.count(1)
        self.lock = threading.Lock()

    def scene_sim(self, ep):
        key = (ep["scene"], ep["robot"])
        with self.lock:
            if key not in self.sims:
                self.sims[key] = SceneSim(self.root, ep["scene"], ep["robot"], self.gpu)
            return self.sims[key]

    def env(self, req):
        e = self.envs.get(req.get("env"))
        if e is None:
            raise KeyError(f"env {req.get('env')} is unknown (closed or never reset)")
        return e

    def handle(self, op, req):
        if op == "hello":
            import habitat_sim
            return {"v": 1, "server": "fantasyvln-habitat/0.1", "simulator": f"habitat-sim {habitat_sim.__version__}",
                    "actions": ["stop", "turn_left", "move_forward", "turn_right"],
                    "action_space": {"move_forward": R.FORWARD_M, "turn_left": R.TURN_DEG, "turn_right": R.TURN_DEG},
                    "sensors": {"views": ["left", "front", "right"], "size": R.VIEW_SIDE},
                    "success_distance": R.SUCCESS_DISTANCE, "max_steps": R.MAX_STEPS}
        if op == "episodes":
            raise NotImplementedError("this server lists no episodes: eval reads them from --data")
        if op == "start":
            sim = self.scene_sim(req["episode"])
            with sim.lock:
                return {"pose": {"position": sim.official_start(), "yaw_deg": 180}}
        if op == "reset":
            sim = self.scene_sim(req["episode"])
            with sim.lock:
                env = Env(sim, req["episode"], req["start"])
                env.enter()
                pose = env.leave()
            i = next(self.ids)
            self.envs[i] = env
            return {"env": i, "pose": pose}
        if op == "close":
            self.envs.pop(req.get("env"), None)
            return {}
        env = self.env(req)
        with env.sim.lock:
            env.enter()
            if op == "step":
                if req["action"] not in ("move_forward", "turn_left", "turn_right"):
                    raise ValueError(f"action {req['action']!r} is not a simulator step")
                env.sim.sim.step(req["action"])
                return {"pose": env.leave()}
            if op == "observe":
                obs = env.sim.sim.get_sensor_observations()
                views = {n: R.ndarray_msg(R.display(obs[f"color_{n}"])) for n in R.VIEW_YAWS_DEG}
                return {"views": views, "pose": env.leave()}
            if op == "distance":
                return {"distance": env.sim.geodesic(env.targets[req["stage"]])}
            if op == "expert":
                follower = env.sim.sim.make_greedy_follower(0, goal_radius=R.SUCCESS_DISTANCE)
                goals = env.targets[req["stage"]]
                best = min(goals, key=lambda g: env.sim.geodesic([g]))
                a = follower.next_action_along(env.sim.sim.pathfinder.snap_point(np.asarray(best, np.float32)))
                return {"action": "stop" if a is None else a}
        raise LookupError(f"unknown op {op!r}")


def make_handler(host):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive

        def reply(self, status, obj):
            body = msgpack.packb(obj, use_bin_type=True)
            self.send_response(status)
            self.send_header("Content-Type", "application/msgpack")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            if self.path == "/healthz":
                body = b"OK\n"
                self.send_response(200)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
            else:
                self.reply(404, R.error_msg("unknown_op", f"GET {self.path}"))

        def do_POST(self):
            n = int(self.headers.get("Content-Length", "0"))
            if n > MAX_BODY:
                return self.reply(413, R.error_msg("bad_request", f"body of {n} bytes"))
            raw = self.rfile.read(n)
            if not self.path.startswith("/v1/"):
                return self.reply(404, R.error_msg("unknown_op", self.path))
            op = self.path[len("/v1/"):]
            try:
                req = msgpack.unpackb(raw, raw=False)
            except Exception as e:  # noqa: BLE001
                return self.reply(400, R.error_msg("bad_request", f"not msgpack: {e}"))
            try:
                out = host.handle(op, req)
                out["ok"] = True
                self.reply(200, out)
            except KeyError as e:
                self.reply(404, R.error_msg("unknown_env", str(e)))
            except (LookupError, ValueError, NotImplementedError) as e:
                self.reply(400, R.error_msg("bad_request", str(e)))
            except Exception:  # noqa: BLE001
                self.reply(500, R.error_msg("env_error", traceback.format_exc()))

        def log_message(self, *args):
            pass

    return Handler


def main():
    ap = argparse.ArgumentParser(description="fvln-env v1 over habitat-sim (LH-VLN semantics)")
    ap.add_argument("--scenes", required=True, help="HM3D root holding train/, val/ and the scene dataset config")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--gpu", type=int, default=0, help="habitat GPU id; -1 renders on the CPU (habitat-sim >= 0.3.2)")
    a = ap.parse_args()
    srv = ThreadingHTTPServer((a.host, a.port), make_handler(Host(a.scenes, a.gpu)))
    print(f"habitat env: fvln-env v1 on http://{a.host}:{srv.server_port}", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
