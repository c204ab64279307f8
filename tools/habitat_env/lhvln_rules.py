"""LH-VLN's bookkeeping for the Habitat side of fvln-env v1, as pure functions.

Nothing here imports habitat-sim, so `python -m unittest tools/habitat_env/test_lhvln_rules.py`
runs anywhere numpy and Pillow are installed. The numbers follow HCPLab-SYSU/LH-VLN @3492080
(habitat_base/config.py, habitat_base/simulation.py, habitat_base/visualization.py) and the
summary in the project's spec notes (habitat.md section 1).
"""

import math
import re

import numpy as np

# Simulator settings (habitat_base/config.py make_setting / make_cfg).
RENDER_SIDE = 512          # all sensors render 512x512
VIEW_SIDE = 366            # display_env resizes to 366x366
CONTRAST = 1.5             # display_env: ImageEnhance.Contrast(1.5)
HFOV_DEG = 90.0            # not set upstream: habitat-sim's default
VIEW_YAWS_DEG = {"left": 60.0, "front": 0.0, "right": -60.0}
FORWARD_M = 0.25
TURN_DEG = 30.0
SUCCESS_DISTANCE = 1.0     # Train.success_dis, strict <
MAX_STEPS = 500            # kept by the Rust loop, reported in hello
START_Z_OFFSET = 0.25      # start = 3rd navigable draw - [0, 0, -0.25]


def sensor_height(robot):
    """Camera height in metres: 0.5 for spot, 1.0 for stretch (config.py)."""
    if robot == "spot":
        return 0.5
    if robot == "stretch":
        return 1.0
    raise ValueError(f"unknown robot {robot!r} (expected spot or stretch)")


def wrap_yaw(deg):
    """Wraps a heading in degrees into (-180, 180]."""
    d = int(round(deg)) % 360
    return d - 360 if d > 180 else d


def yaw_to_quaternion(yaw_deg):
    """NavGen heading (180 = identity) to a habitat rotation quaternion (w, x, y, z) about +Y.

    The world rotation is radians(yaw_deg - 180), counter-clockwise seen from above
    (`turn_left` adds 30 degrees).
    """
    theta = math.radians(yaw_deg - 180)
    return (math.cos(theta / 2), 0.0, math.sin(theta / 2), 0.0)


def quaternion_to_yaw(q):
    """A rotation about +Y (w, x, y, z) to the NavGen heading in whole degrees, (-180, 180]."""
    w, _, y, _ = q
    theta = 2.0 * math.atan2(y, w)
    return wrap_yaw(math.degrees(theta) + 180.0)


def official_start_position(third_draw):
    """LH-VLN's start position from the pathfinder's third seeded draw.

    habitat_sim.Simulator seeds its pathfinder with sim_cfg.random_seed (0) and draws once in
    initialize_agent while it is built; SceneSimulator.__init__ calls initialize_agent(0)
    (second draw) and then get_random_navigable_point() (third draw), sets the agent there plus
    0.25 m along +z with the identity rotation, and takes one silent `move_forward`. The
    caller makes the three draws; this adds the offset. The forward step is the Rust loop's.
    """
    p = np.asarray(third_draw, dtype=np.float64)
    return [float(p[0]), float(p[1]), float(p[2] + START_Z_OFFSET)]


_MOVE_TO = re.compile(r"""Move_to\(\s*['"](?P<arg>[^'"]+)['"]\s*\)""")


def parse_move_to(entry):
    """`Move_to('vacuum_cleaner_4')` -> ('vacuum cleaner', '4'): the region is the part after
    the last underscore, the category the rest with underscores as spaces (utils/dataset.py)."""
    m = _MOVE_TO.search(entry)
    if not m:
        raise ValueError(f"not a Move_to subtask: {entry!r}")
    cat, sep, region = m.group("arg").rpartition("_")
    if not sep or not cat or not region:
        raise ValueError(f"Move_to argument without _<region>: {entry!r}")
    return cat.replace("_", " "), region


def target_centers(objects, category, region):
    """Centers of the target instances: objects of `category` in the region whose id, less its
    first character, equals `region` (get_coord: `region.id[1:] == region_id`).

    `objects` is a list of (category_name, region_id, center_xyz) as read from the semantic
    scene. Category names compare case-insensitively with `_` as a space.
    """
    norm = lambda s: s.replace("_", " ").strip().lower()
    want = norm(category)
    return [list(map(float, c)) for (name, rid, c) in objects
            if norm(name) == want and rid[1:] == region]


def min_distance(distances):
    """The geodesic distance to the nearest instance; inf when none is reachable."""
    finite = [d for d in distances if d is not None and math.isfinite(d)]
    return min(finite) if finite else math.inf


def is_success(distance):
    """Stage success on `stop`: strictly within 1 m of the nearest instance."""
    return distance < SUCCESS_DISTANCE


def display(rgba, side=VIEW_SIDE, contrast=CONTRAST):
    """display_env: RGBA (H, W, 4) uint8 -> RGB (side, side, 3) uint8 after the contrast step
    and the resize (PIL's `resize` with its default filter, bicubic, as upstream calls it)."""
    from PIL import Image, ImageEnhance

    arr = np.asarray(rgba, dtype=np.uint8)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3|4) image, got {arr.shape}")
    img = Image.fromarray(arr[:, :, :3], "RGB")
    img = ImageEnhance.Contrast(img).enhance(contrast)
    img = img.resize((side, side), Image.BICUBIC)
    return np.asarray(img, dtype=np.uint8)


def ndarray_msg(arr):
    """An array in openpi's numpy encoding (the fvln-env v1 image format)."""
    arr = np.ascontiguousarray(arr)
    return {"__ndarray__": True, "data": arr.tobytes(), "dtype": arr.dtype.str, "shape": list(arr.shape)}


def ndarray_from_msg(m):
    """The inverse of `ndarray_msg` (str or bytes keys)."""
    g = lambda k: m[k] if k in m else m[k.encode()]
    dtype = g("dtype")
    dtype = dtype.decode() if isinstance(dtype, bytes) else dtype
    return np.frombuffer(g("data"), dtype=np.dtype(dtype)).reshape(g("shape"))


def error_msg(kind, message):
    """A protocol error reply."""
    return {"ok": False, "error": kind, "message": message}
