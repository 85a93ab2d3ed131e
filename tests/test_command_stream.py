"""drivers.command_stream against the emulated box (sim.box) in-process: a client that misses
cycles, as a Python client on a loaded machine does, with the box bridging them by
constant-acceleration extrapolation. States reach the stream in float32, as on the wire."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.command_stream import CommandStream, Headroom, box_history, brake_profile, end_state
from drivers.config import scenario_from_dict
from drivers.robot_model import limits_for
from hil.planning.timing import time_path
from sim.box import ControllerBox
from sim.backends import box_for

LIM = limits_for("panda")
SPEED = 0.5


def reference(box: ControllerBox, rng: np.random.Generator, pieces: int = 4) -> np.ndarray:
    pts = [box.q.copy()]
    for _ in range(pieces):
        pts.append(pts[0] + rng.uniform(-0.4, 0.4, 7) * np.array([1, 0.5, 1, 0.5, 1, 1, 1]))
    return np.vstack([time_path(np.array(pts[i:i + 2]), LIM, SPEED).positions for i in range(pieces)])


def f32(x) -> np.ndarray:
    return np.float32(x).astype(float)


def drive(seed: int, smooth: bool, p_late: float = 0.01, max_late: int = 9, stop_at: int = -1):
    """One motion; with probability ``p_late`` per cycle the client is 1..max_late cycles late
    (those cycles get no command). Returns (box outcome, stream, commands sent per cycle)."""
    rng = np.random.default_rng(seed)
    box = box_for(scenario_from_dict({"seed": 3}))
    ref = reference(box, rng)
    box.start_motion()
    stream = CommandStream(ref, Headroom.of(LIM, SPEED))
    sent = []
    while True:
        tick, q_d, dq_d, ddq_d = box.cycle, f32(box.state().q_d), f32(box.dq), f32(box.ddq)
        if stop_at >= 0 and len(sent) == stop_at:
            hist = box_history(q_d, dq_d, ddq_d)
            stream.retarget(brake_profile(*end_state(hist), LIM.scaled(SPEED)), tick, hist)
        if smooth:
            u, finished = stream.command(tick, q_d, dq_d, ddq_d)
        else:  # jump back onto the reference
            if stream.tick0 is None:
                stream.tick0 = tick + 1
            u = stream.ref_at(tick + 1)
            finished = tick + 1 - stream.tick0 >= len(stream.ref) - 1
        late = int(rng.integers(1, max_late + 1)) if rng.random() < p_late else 0
        if late:  # the command answers a state the box has left behind: discarded
            out = box.stream(np.tile(u, (late, 1)), missing=np.ones(late, dtype=bool), finished=False)
        else:
            sent.append((tick + 1, u))
            out = box.stream(u[None], finished=finished)
        if out.status != "running":
            return out, stream, ref, sent


def test_without_gaps_the_commands_are_the_reference_rows_exactly():
    out, stream, ref, sent = drive(0, smooth=True, p_late=0.0)
    assert out.status == "finished" and stream.rejoins == 0
    assert np.array_equal(np.array([u for _, u in sent]), ref)


def test_jumping_back_after_a_bridged_gap_is_a_discontinuity_reflex():
    outs = [drive(seed, smooth=False)[0] for seed in range(6)]
    bad = [o for o in outs if o.status == "aborted"]
    assert len(bad) >= 3
    assert all("joint_motion_generator_acceleration_discontinuity" in o.errors.names for o in bad)


@pytest.mark.parametrize("seed", range(8))
def test_the_stream_returns_to_the_reference_within_the_limits(seed):
    out, stream, ref, sent = drive(seed, smooth=True)
    assert out.status == "finished", (out.errors, out.detail)
    assert stream.rejoins >= 5  # the client really was late, often
    tick0 = stream.tick0
    # every gap is closed: most commands, and the last, are the reference's own rows, bit for bit
    on_ref = [np.array_equal(u, ref[min(t - tick0, len(ref) - 1)]) for t, u in sent]
    assert on_ref[-1] and np.array_equal(sent[-1][1], ref[-1])
    assert np.mean(on_ref) > 0.8, np.mean(on_ref)


def test_braking_from_the_box_state_after_gaps_is_smooth():
    for seed in range(4):
        out, stream, ref, sent = drive(seed, smooth=True, p_late=0.02, stop_at=700)
        assert out.status == "finished", (out.errors, out.detail)
        assert len(sent) < len(ref) - 100  # it stopped early
        assert np.abs(box_dq(out)).max() < 1e-9  # at rest on its own commands


def box_dq(out) -> np.ndarray:
    assert len(out.tail), "the box keeps a tail of the last cycles"
    return out.tail.dq[-1]


def test_box_history_and_end_state_of_a_quadratic():
    t = np.array([-2e-3, -1e-3, 0.0])
    q = 0.3 + 0.7 * t[:, None] + 0.5 * 4.0 * t[:, None] ** 2 + np.zeros((3, 7))
    dq, ddq = (q[2] - q[1]) / 1e-3, (q[2] - 2 * q[1] + q[0]) / 1e-6
    hist = box_history(q[2], dq, ddq)
    assert np.allclose(hist, q, atol=1e-15)
    p, v, a = end_state(hist)
    assert np.allclose(p, 0.3) and np.allclose(v, 0.7, atol=1e-9) and np.allclose(a, 4.0, atol=1e-6)


def test_bad_reference_is_rejected():
    with pytest.raises(ValueError, match="shape"):
        CommandStream(np.zeros((5, 6)), Headroom.of(LIM, SPEED))
