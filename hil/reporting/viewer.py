"""``hil view``: a run in 3D in the browser (viser), replayed from what the run records.

The viewer reads a run directory: ``scenario.toml``, ``plan.json`` and ``journal.jsonl`` (and
the TIFF projections the journal names). It never talks to the arm or the box, so a live view
(``hil run --view``, which starts ``hil view --follow`` beside the run) changes nothing the
box sees; with ``follow`` it rereads the journal as it grows, at most ``follow_hz`` times a
second; while no browser is connected it only adds the new frames and draws nothing, and
it draws the latest frame when one connects.

The timeline has one frame per journal record that moves or reports something (an exposure,
a reflex, a recovery, a failed way-point, a monitor stop, the run's start and end). Frame k
shows the state after record k:

* the Panda's link meshes (pybullet_data's, as the lab uses them: ``drivers.link_geometry``)
  at the last measured joints (``q_meas`` of an exposure, ``q_after`` of a recovery), the
  holder's POM cylinder and the sample box at the flange;
* the source (a sphere at ``-source_to_isocentre_m`` on lab x), the beam as a cone of lines
  from the focal spot to the detector's corners, the detector with the latest projection on
  its face;
* the way-point sphere: one marker per way-point of the plan at ``isocentre - R d`` (R =
  ``MARKER_RADIUS_M``, d its view direction in the sample frame, drawn in the lab frame as if
  the sample did not turn: where the source is, seen from the sample), coloured by status:
  reached, pending, lost in execution (a reflex), not selected, unreachable; the homing
  exposures as markers of their own;
* text: the box's mode and the latest event (reflex, recovery, monitor stop), the box time,
  the counts;
* at a monitor stop, the monitor's point cloud (``monitor/stopNNN.ply``, when it was written)
  and its closest point.

Frames: the lab frame, m (z up, the isocentre at the origin, the beam along +x).
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from drivers.config import ConfigError, Scenario, load_scenario
from drivers.link_geometry import LINK_COUNT, link_mesh
from drivers.robot_model import base_transform, forward_kinematics, holder_frames, home_rad
from hil.planning.plan_store import Plan, PlanFileError, load_plan_file

Log = Callable[[str], None]

#: Radius of the way-point sphere drawn around the isocentre, m.
MARKER_RADIUS_M = 0.25
#: Marker size, m.
MARKER_SIZE_M = 0.012
#: The largest side of the projection shown on the detector, px (the image is binned down).
IMAGE_PX = 160

#: Way-point statuses and their colours (RGB 0..255), in legend order.
STATUS_COLOURS = {
    "reached": (20, 20, 20), "pending": (150, 150, 150), "lost": (230, 0, 0), "homing": (240, 160, 0),
    "not_selected": (110, 170, 220), "unreachable": (215, 215, 215)}
#: Journal records that make a frame of the timeline.
FRAME_RECORDS = ("start", "exposure", "reflex", "recovery", "failed", "monitor_stop", "monitor_clear",
                 "user_stop", "user_stop_released", "aborted", "done")


class ViewError(Exception):
    """The run directory cannot be shown (the message says which file and why)."""


@dataclass
class Frame:
    """The state of the run after one journal record."""

    index: int
    record: str
    time_s: float
    q: np.ndarray
    status: np.ndarray            # (N,) per way-point, keys of STATUS_COLOURS (homing apart)
    homing: list                  # view directions (sample frame) of the homing exposures so far
    mode: str
    event: str
    image: Optional[str]
    stop: Optional[dict] = None


class JournalTail:
    """The records appended to a journal since the last call: reads only the new bytes, and
    only complete lines (a line the run is still writing waits for the next call)."""

    def __init__(self, path: Path, offset: int = 0):
        self.path, self.offset = path, offset

    def new_records(self) -> list[dict]:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.offset)
                chunk = fh.read()
        except FileNotFoundError:
            return []
        end = chunk.rfind(b"\n")
        if end < 0:
            return []
        self.offset += end + 1
        out = []
        for line in chunk[:end].splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:  # a line cut off by a kill: skipped, as read_journal does
                continue
        return out


@dataclass
class RunData:
    """What a run directory holds, for the view."""

    run_dir: Path
    scenario: Scenario
    plan: Plan
    records: list = field(default_factory=list)
    journal_offset: int = 0  # bytes of journal.jsonl that ``records`` holds (complete lines)


def load_run_data(run_dir: "str | Path") -> RunData:
    """Read ``scenario.toml``, ``plan.json`` and ``journal.jsonl`` (may be missing: a run that has
    not started) of a run directory; ViewError naming the file when one is missing or damaged."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ViewError(f"{d}: no such run directory")
    for name in ("scenario.toml", "plan.json"):
        if not (d / name).is_file():
            raise ViewError(f"{d}: not a run directory (no {name}); a run directory is what `hil run` writes")
    try:
        scenario = load_scenario(d / "scenario.toml")
    except ConfigError as exc:
        raise ViewError(f"{d / 'scenario.toml'}: {exc}") from None
    try:
        plan = load_plan_file(d / "plan.json", None, None)
    except PlanFileError as exc:
        raise ViewError(f"{d / 'plan.json'} is damaged: {exc.reason}") from None
    tail = JournalTail(d / "journal.jsonl")
    return RunData(d, scenario, plan, tail.new_records(), tail.offset)


class Timeline:
    """The frames of a run (module docstring), built record by record: ``add`` appends the
    frame of one journal record (if it makes one), so a growing journal costs only its new
    records. Frame 0 is the plan before any record."""

    def __init__(self, data: RunData):
        plan = data.plan
        self.status = np.array([{"planned": "pending", "not_selected": "not_selected"}.get(str(s), "unreachable")
                                for s in plan.status], dtype=object)
        q = np.asarray(plan.start_q, float) if plan.start_q is not None else home_rad(data.scenario)
        self.frames = [Frame(0, "plan", 0.0, q, self.status.copy(), [], "idle", "plan loaded", None)]
        self.q, self.t = q, 0.0
        self.homing: list = []
        self.mode, self.event = "idle", ""
        self.image: Optional[str] = None
        self.stop: Optional[dict] = None
        for rec in data.records:
            self.add(rec)

    def add(self, rec: dict) -> None:
        kind = rec.get("type")
        if kind not in FRAME_RECORDS:
            return
        self.t = float(rec.get("time_s") or self.t)
        if kind == "start":
            self.mode, self.event = "move", "run started" + (" (resumed)" if rec.get("resumed") else "")
        elif kind == "exposure":
            self.q = np.asarray(rec.get("q_meas") or rec.get("q_cmd"), float)
            self.mode = "move"
            if rec.get("homing"):
                self.homing = self.homing + [rec.get("direction")]
                self.event = "homing exposure (not for use)"
            else:
                self.status[int(rec["waypoint"])] = "reached"
                self.event = f"way-point {rec['waypoint']} imaged"
            self.image = rec.get("image", self.image)
            self.stop = None
        elif kind == "reflex":
            self.mode = "reflex"
            self.event = (f"reflex on the way to way-point {rec.get('waypoint')}: "
                          f"{', '.join(rec.get('errors', []))}")
        elif kind == "recovery":
            self.mode, self.event = "move", "automatic error recovery"
            if rec.get("q_after") is not None:
                self.q = np.asarray(rec["q_after"], float)
        elif kind == "failed":
            self.status[int(rec["waypoint"])] = "lost"
            self.event = f"way-point {rec['waypoint']} lost"
        elif kind == "monitor_stop":
            self.mode, self.stop = "monitor stop", rec
            if rec.get("q_rest") is not None:
                self.q = np.asarray(rec["q_rest"], float)
            d = rec.get("distance_m")
            self.event = (f"monitor stop on the way to way-point {rec.get('waypoint')}: {rec.get('reason')}"
                          + (f" ({d * 100:.1f} cm from link {rec.get('link')})" if d is not None else ""))
        elif kind == "monitor_clear":
            self.mode, self.event, self.stop = "move", "monitor: workspace clear again", None
        elif kind in ("user_stop", "user_stop_released"):
            self.mode = "user stop" if kind == "user_stop" else "move"
            self.event = kind.replace("_", " ")
        elif kind == "aborted":
            self.mode, self.event = "aborted", f"run aborted: {rec.get('reason')}"
        elif kind == "done":
            self.mode, self.event = "idle", "run complete"
        self.frames.append(Frame(len(self.frames), kind, self.t, self.q, self.status.copy(), list(self.homing),
                                 self.mode, self.event, self.image, self.stop))


def timeline(data: RunData) -> list[Frame]:
    """The frames of the run (``Timeline``)."""
    return Timeline(data).frames


# ---------------------------------------------------------------------------------------
# the scene

def _wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix (3, 3)."""
    m = np.asarray(r, float)
    w = math.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """A unit icosahedron (12 vertices, 20 triangles): the way-point marker."""
    p = (1 + math.sqrt(5)) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def projection_thumbnail(path: Path) -> np.ndarray:
    """A TIFF projection as an (h, w, 3) uint8 image of at most IMAGE_PX a side (every b-th
    pixel, contrast from the 1st to the 99th percentile)."""
    import tifffile

    full: Any
    try:  # an uncompressed TIFF (ours): read only every b-th pixel of every b-th row
        full = tifffile.memmap(path, mode="r")
    except ValueError:
        full = tifffile.imread(path)
    b = max(1, int(math.ceil(max(full.shape) / IMAGE_PX)))
    img = np.asarray(full[::b, ::b], float)
    del full
    lo, hi = np.percentile(img, (1, 99))
    g = np.clip((img - lo) / max(hi - lo, 1e-9), 0, 1)
    return np.repeat((g * 255).astype(np.uint8)[..., None], 3, axis=2)


class RunViewer:
    """A viser server showing one run directory (module docstring).

    ``start()`` builds the scene and the controls and returns the URL; ``show(k)`` shows frame k;
    ``follow`` rereads the journal as the run writes it. ``nodes()`` lists what the scene holds
    (what a test checks). ``port = 0`` takes any free port (``start`` returns the URL with it)."""

    def __init__(self, run_dir: "str | Path", host: str = "127.0.0.1", port: int = 8080, follow: bool = False,
                 follow_hz: float = 2.0, log: Log = print):
        self.data = load_run_data(run_dir)
        self._timeline = Timeline(self.data)
        self.frames = self._timeline.frames  # grows in place as the journal does (follow)
        self.host, self.port, self.follow, self.follow_hz, self.log = host, port, follow, follow_hz, log
        self.current = -1
        self._image_name: Optional[str] = None
        self._catch_up = False  # following with nobody looking: frames added, not drawn
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.server: Any = None
        self.handles: dict[str, Any] = {}

    # -- set-up --------------------------------------------------------------------------
    def start(self) -> str:
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.port, label="robotic CT run", verbose=False)
        self.port = int(self.server.get_port())
        sc = self.data.scenario
        scene = self.server.scene
        scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (-0.55, -1.75, 0.75), (0.15, -0.3, -0.05), (0.0, 0.0, 1.0)
        self._static_scene(sc)
        self._arm_meshes()
        self._markers()
        gui = self.server.gui
        self.handles["text"] = gui.add_markdown("")
        n = len(self.frames) - 1
        self.handles["slider"] = gui.add_slider("time (frame)", min=0, max=max(n, 1), step=1, initial_value=n)
        self.handles["play"] = gui.add_checkbox("play", initial_value=False)
        self.handles["slider"].on_update(lambda _: self.show(int(self.handles["slider"].value)))
        self.show(n)
        self._spawn(self._player)
        if self.follow:
            self.server.on_client_connect(self._on_connect)
            self._spawn(self._follower)
        url = f"http://{self.host}:{self.port}"
        self.log(f"viewing {self.data.run_dir} at {url} ({len(self.frames)} frames"
                 + (", following the journal" if self.follow else "") + ")")
        return url

    def _spawn(self, fn) -> None:
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        self._threads.append(t)

    def _static_scene(self, sc: Scenario) -> None:
        scene, lab = self.server.scene, sc.lab
        scene.add_grid("/lab/table", width=lab.table_size_m[0], height=lab.table_size_m[1],
                       position=(lab.table_centre_xy_m[0], lab.table_centre_xy_m[1], lab.table_top_z_m))
        src = np.array([-lab.source_to_isocentre_m, 0.0, 0.0])
        self.handles["source"] = scene.add_icosphere("/lab/source", radius=0.02, color=(255, 200, 0),
                                                     position=tuple(src))
        half = lab.detector_cols * lab.detector_pixel_pitch_m / 2, lab.detector_rows * lab.detector_pixel_pitch_m / 2
        det_x = lab.isocentre_to_detector_m
        corners = np.array([[det_x, sy * half[0], sz * half[1]] for sy, sz in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        seg = np.concatenate([np.stack([np.repeat(src[None], 4, 0), corners], 1),
                              np.stack([corners, np.roll(corners, -1, 0)], 1)])
        self.handles["beam"] = scene.add_line_segments("/lab/beam", points=seg.astype(np.float32),
                                                       colors=(255, 170, 0), thickness=1.5,
                                                       thickness_units="screen")
        # the detector's face looks back at the source (-x); an image lies in its local xy plane and
        # faces its local +z: local x -> lab -y, local y -> lab +z, local z -> lab -x
        r = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        self._det_pose = (_wxyz(r), (det_x, 0.0, 0.0))
        self.handles["detector"] = scene.add_box("/lab/detector", dimensions=(lab.detector_housing_depth_m,
                                                 2 * half[0] + 2 * lab.detector_housing_margin_m,
                                                 2 * half[1] + 2 * lab.detector_housing_margin_m),
                                                 color=(60, 60, 70), position=(det_x + lab.detector_housing_depth_m / 2 + 0.002, 0, 0))
        self._det_size = (2 * half[0], 2 * half[1])

    def _arm_meshes(self) -> None:
        scene = self.server.scene
        for link in range(LINK_COUNT):
            v, f = link_mesh(link)
            self.handles[f"link{link}"] = scene.add_mesh_simple(f"/arm/link{link}", vertices=v.astype(np.float32),
                                                                 faces=f.astype(np.uint32), color=(235, 235, 240))
        sc = self.data.scenario
        h, s = sc.holder, sc.sample
        self._holder = holder_frames(h, s)
        self.handles["cylinder"] = scene.add_cylinder(
            "/arm/holder_cylinder", radius=h.cylinder_outer_diameter_m / 2, height=h.cylinder_height_m,
            color=(230, 225, 210), opacity=0.5)
        self.handles["sample"] = scene.add_box("/arm/sample", dimensions=tuple(s.size_m), color=(200, 60, 60))

    def _markers(self) -> None:
        v, f = _icosphere()
        self._marker_mesh = (v * MARKER_SIZE_M / 2, f)
        d = np.asarray(self.data.plan.directions, float)
        self._marker_pos = (-MARKER_RADIUS_M * d).astype(np.float32)

    # -- frames --------------------------------------------------------------------------
    def show(self, k: int) -> None:
        """Show frame ``k`` (clipped to the timeline)."""
        with self._lock:
            k = int(min(max(k, 0), len(self.frames) - 1))
            fr = self.frames[k]
            self._pose_arm(fr.q)
            self._status_markers(fr)
            if fr.image != self._image_name:
                self._show_image(fr.image)
            self._show_stop(fr)
            counts = {s: int(np.sum(fr.status == s)) for s in STATUS_COLOURS if s != "homing"}
            counts["homing"] = len(fr.homing)
            self.handles["text"].content = (
                f"**{self.data.run_dir.name}**, frame {k} / {len(self.frames) - 1}, box time {fr.time_s:.1f} s\n\n"
                f"**box mode:** {fr.mode}  \n**latest event:** {fr.event or '-'}\n\n"
                + ", ".join(f"{name.replace('_', ' ')} {c}" for name, c in counts.items() if c))
            self.current = k

    def _pose_arm(self, q: np.ndarray) -> None:
        lab = self.data.scenario.lab
        frames = forward_kinematics(np.asarray(q, float), base_transform(lab.robot_base_xyz_m,
                                                                          math.radians(lab.robot_base_yaw_deg)))
        for link in range(LINK_COUNT):
            h = self.handles[f"link{link}"]
            h.wxyz, h.position = _wxyz(frames[link][:3, :3]), tuple(frames[link][:3, 3])
        flange = frames[8]
        cyl = flange @ self._holder["cylinder"]
        hh = self.data.scenario.holder.cylinder_height_m
        c = cyl.copy()
        c[:3, 3] = cyl[:3, 3] + cyl[:3, 2] * hh / 2  # viser's cylinder is centred on its origin
        self.handles["cylinder"].wxyz, self.handles["cylinder"].position = _wxyz(c[:3, :3]), tuple(c[:3, 3])
        smp = flange @ self._holder["sample_centre"]
        self.handles["sample"].wxyz, self.handles["sample"].position = _wxyz(smp[:3, :3]), tuple(smp[:3, 3])

    def _status_markers(self, fr: Frame) -> None:
        scene = self.server.scene
        v, f = self._marker_mesh
        for name, colour in STATUS_COLOURS.items():
            if name == "homing":
                dirs = np.asarray([d for d in fr.homing if d is not None], float).reshape(-1, 3)
                pos = (-MARKER_RADIUS_M * 1.08 * dirs).astype(np.float32)
            else:
                pos = self._marker_pos[fr.status == name]
            key = f"markers/{name}"
            old = self.handles.pop(key, None)
            if old is not None:
                old.remove()
            if len(pos):
                self.handles[key] = scene.add_batched_meshes_simple(
                    f"/waypoints/{name}", vertices=v.astype(np.float32), faces=f.astype(np.uint32),
                    batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(pos), 1)).astype(np.float32),
                    batched_positions=pos, batched_colors=np.array(colour, np.uint8))
                self.handles[key].count = len(pos)

    def _show_image(self, name: Optional[str]) -> None:
        """The projection ``name`` (relative to the run directory) on the detector; none: no image."""
        old = self.handles.pop("projection", None)
        if old is not None:
            old.remove()
        self._image_name = name
        path = self.data.run_dir / name if name else None
        if path is None or not path.exists():
            return
        img = projection_thumbnail(path)
        wxyz, pos = self._det_pose
        self.handles["projection"] = self.server.scene.add_image(
            "/lab/projection", img, render_width=self._det_size[0], render_height=self._det_size[1],
            wxyz=wxyz, position=pos)

    def _show_stop(self, fr: Frame) -> None:
        for key in ("stop_cloud", "stop_point"):
            old = self.handles.pop(key, None)
            if old is not None:
                old.remove()
        if fr.stop is None:
            return
        if fr.stop.get("point") is not None:
            self.handles["stop_point"] = self.server.scene.add_icosphere(
                "/monitor/closest_point", radius=0.015, color=(255, 0, 0), position=tuple(fr.stop["point"]))
        n = sum(1 for f in self.frames[:fr.index + 1] if f.record == "monitor_stop")
        ply = self.data.run_dir / "monitor" / f"stop{n:03d}.ply"
        if ply.exists():
            import open3d as o3d

            pcd = o3d.io.read_point_cloud(ply)
            pts = np.asarray(pcd.points, np.float32)
            cols = (np.asarray(pcd.colors) * 255).astype(np.uint8) if pcd.has_colors() else (120, 120, 120)
            self.handles["stop_cloud"] = self.server.scene.add_point_cloud("/monitor/cloud", pts, cols,
                                                                           point_size=0.006)

    # -- threads ---------------------------------------------------------------------------
    def _player(self) -> None:
        while not self._stop.wait(0.2):
            if self.handles["play"].value:
                k = self.current + 1
                if k >= len(self.frames):
                    self.handles["play"].value = False
                    continue
                self.handles["slider"].value = k  # moves the slider too; its callback shows the frame

    def _follower(self) -> None:
        """Follow the journal as the run writes it: only its new records, at most follow_hz
        times a second, and in this process only (``hil run --view`` runs it at low priority)."""
        tail = JournalTail(self.data.run_dir / "journal.jsonl", self.data.journal_offset)
        while not self._stop.wait(1.0 / self.follow_hz):
            new = tail.new_records()
            if not new:
                continue
            with self._lock:
                at_end = self._catch_up or self.current == len(self.frames) - 1
                for rec in new:
                    self.data.records.append(rec)
                    self._timeline.add(rec)
                self.handles["slider"].max = max(len(self.frames) - 1, 1)
                if not self.server.get_clients():  # nobody is looking: draw when someone connects
                    self._catch_up = at_end
                    continue
                self._catch_up = False
                if at_end:
                    self.handles["slider"].value = len(self.frames) - 1

    def _on_connect(self, _client: Any) -> None:
        """A browser connected while following: show it the run's latest frame."""
        with self._lock:
            if self._catch_up:
                self._catch_up = False
                self.handles["slider"].value = len(self.frames) - 1

    def nodes(self) -> dict[str, int]:
        """What the scene holds: node name -> instances (way-point markers) or 1."""
        with self._lock:
            return {k: int(getattr(h, "count", 1)) for k, h in self.handles.items()
                    if k not in ("text", "slider", "play")}

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        if self.server is not None:
            self.server.stop()
