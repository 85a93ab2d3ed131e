"""The FCI server: the emulated controller box behind the real Franka Control Interface
protocol (version 10), so the unmodified pylibfranka 0.21.x drives the simulated arm.

Run it as its own process (pylibfranka holds the Python GIL in its blocking calls, so a
server thread beside a client in one interpreter deadlocks)::

    python -m sim.fci_server --config configs/default.toml [--set key=value ...]
        [--host 127.0.0.1] [--port 1337] [--fault-port 1338]

and connect with ``pylibfranka.Robot("127.0.0.1", RealtimeConfig.kIgnore)``. libfranka
always connects to TCP port 1337; to run several servers on one machine give each its own
loopback address (``--host 127.0.0.2``: all of 127.0.0.0/8 is the loopback interface).

What it does. One single-threaded loop multiplexes the sockets (``select``) and runs the
box at 1 kHz: every tick advances the box (``sim.box.ControllerBox``) by one 1 ms cycle and
sends one RobotState datagram whose ``message_id`` is the box's cycle counter. During a
motion each tick feeds the box the client's command for the previous state (joint
positions; joint velocities are integrated over 1 ms from the last desired position).

Timing rules (checks are keyed to message ids, never to wall time):

* A tick is due 1 ms after the previous one. A tick that starts more than 0.25 ms late
  restarts the schedule from itself (no burst of catch-up ticks), so the emulator's own
  lateness never shortens the time a client has to answer and never causes a reflex; box
  time then simply falls behind wall time.
* A motion starts in the box at the client's first command (libfranka sends it only for
  the second state that shows the motion); the box waits up to ``box.bridge_cycles`` ticks
  for it. Fault times (``after_s``) count from that first command.
* The command for tick c+1 must answer state c: its ``message_id`` must equal the id of the
  latest state sent (or be at most ``max_command_lag`` ids older, and newer than the last
  command used). ASSUMPTION (``command_window_s``, default 0.9 ms): the client has at least
  that long after state c was sent; a tick whose command has not come yet waits for it up
  to then (the real box computes a cycle in microseconds, this one needs a few hundred of
  Python, which must not be charged to the client). A tick without such a command is
  *missing*: the box bridges missing cycles by constant-acceleration extrapolation and raises
  communication_constraints_violation after ``box.bridge_cycles`` consecutive ones (and, if
  ``box.min_success_rate`` > 0, when the success rate over the last 100 cycles falls below
  it). These are stated assumptions: the real box's thresholds are not documented.
* When the box's clock jumps (braking to rest after a reflex or a stop, automatic error
  recovery, the three hold cycles after motion_generation_finished) the server sends the
  new state at once and then pauses the stream for as long as the jump (resending the last
  state every 0.1 s so the client's 1 s receive timeout never fires), so box time keeps pace
  with wall time. The response of AutomaticErrorRecovery is sent when its motion has
  elapsed, as on the real box.

Sessions. One client at a time. A new connection holds nothing until its Connect request
has arrived: until then it is only read (every connection still in its handshake is served
by the loop beside the session, so one that stalls blocks nobody), and one that has not sent
a complete Connect within ``HANDSHAKE_TIMEOUT_S`` (2 s) is logged and closed. A client whose
Connect arrives while another one is served waits up to ``busy_grace_s`` for the first to
leave (this absorbs the race of a client reconnecting right after closing), then is refused:
its Connect is answered with status 2 (not in the protocol; libfranka reports "Protocol error
during connection attempt") and the connection is closed. A client that
vanishes mid-motion (TCP closed) makes the box brake to rest (Idle); one that stops sending
UDP commands ends in communication_constraints_violation (Reflex), exactly as the box rules
say. Malformed TCP data (bad header, huge size field, truncated message, commands before
Connect) is logged and ends that connection; unknown command ids are logged and skipped;
wrong-size requests of known commands are rejected with the command's rejection status.
Nothing a client sends crashes the server, and the next client is served.

Fault injection side channel: a UDP port on the loopback interface (``--fault-port``,
default 1338; 0 picks a free port, -1 disables it) takes one JSON object per datagram and
answers with one JSON object:

* a fault, with the keys of a ``[[faults]]`` entry (``drivers.config.FaultConfig``), e.g.
  ``{"kind": "reflex", "reflex": "cartesian_reflex", "motion": 2, "after_s": 0.1}``;
  ``"motion"`` may also be ``"next"`` (the next motion to start) or ``"current"`` (the
  running one). It goes to ``ControllerBox.inject``; the scenario's own ``[[faults]]`` apply too.
* ``{"cmd": "status"}``: the box's time, mode, errors, motion index and joint positions.

The answer is ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``.

Logging goes to stderr, every line stamped with the box time. When the sockets are bound
the server prints ``fci_server: listening on HOST:PORT ...`` on stdout.

Frames on the wire: O is the robot base (link0; the lab's base pose is not applied), F the
flange (link8), NE the nominal end effector = the holder's ``sample_centre`` frame
(``drivers.robot_model.holder_frames``), EE = NE @ NE_T_EE (SetNEToEE), K = EE @ EE_T_K
(SetEEToK). m_ee is the holder mass (``holder.mass_kg``), centred in the POM cylinder.
The box models no dynamics: tau_J is the gravity torque of the model (pinocchio, on the
URDF served to the client plus the holder) plus the box's external torque estimate.

The package, by concern (each part of ``FciServer`` is a mixin in its own module; the class
is in ``server``)::

    common       the logger, the defaults (DEFAULT_*), timing and connection constants
    description  the served robot: the GetRobotModel URDF (franka_urdf), EndEffector, the
                 pinocchio kinematics of the served model
    server       FciServer: its construction, sockets, the select loop and the 1 ms schedule
    sessions     TCP: accepting, handshakes, the waiting queue, the session, dispatching requests
    commands     the request handlers (Connect, Move, StopMove, setters, recovery, model)
    motion       the 1 kHz tick: feeding the client's commands to the box, ending motions
    state        UDP: the RobotState datagram out, the RobotCommand datagrams in
    faults       the fault-injection side channel and the status (with tick timing) it reports
    cli          the command line, main() (``python -m sim.fci_server`` runs it)
"""
