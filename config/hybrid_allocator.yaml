# Default parameters of the hybrid_allocator node (msg_conventions.md has the full table): the
# paper's normalised X vehicle. Other vehicles: config/vehicles/*.yaml (given after this file,
# or alone: every parameter they leave out keeps the default below).
#   ros2 run hybrid_allocator_ros hybrid_allocator --ros-args --params-file config/hybrid_allocator.yaml
# Keyed /** so that it applies under any namespace and node name (-r __ns:=/rov).
# Every parameter except diagnostic_period, batch_outputs, thrusters.*, robot_description,
# output.order and qos_overrides can be changed at run time with `ros2 param set /hybrid_allocator NAME VALUE`;
# it takes effect from the next message. Integers are accepted for double parameters
# (1 -> 1.0), integral doubles for integer ones (100.0 -> 100; 99.5 is rejected).
/**:
  ros__parameters:
    # Fixed-point iteration (paper eq. 15-21)
    epsilon: 0.001          # (0, 1): eq. 15 trade-off of residual against effort
    tol: 1.0e-9             # (0, 1]: stop when |Delta J| < tol (eq. 21)
    max_iterations: 20      # 0..1000 per allocation; an exact finite step follows either way
    warm_start: true        # start from the previous solution
    # Commands outside the attainable set: least_squares | truncation | scaling
    mode: least_squares
    W_v: [1.0, 1.0, 1.0]    # weights on (tau_X, tau_Y, tau_N), or 9 values for a 3x3 matrix
    # Thruster geometry (start-up only). paper: the paper's normalised X (B of eq. 5, HT1..HT4);
    # parameters: thrusters.names/x/y/angle/max_forward/max_reverse (3 to 6 thrusters, m, rad
    # and N in the thrusters.frame axes); urdf: robot_description (parameter, else the latched topic).
    thrusters.source: paper
    thrusters.frame: frd            # axes of thrusters.x/y/angle (frd | flu)
    thrusters.names: []           # paper: [] means HT1..HT4
    thrusters.x: []
    thrusters.y: []
    thrusters.angle: []
    thrusters.max_forward: []
    thrusters.max_reverse: []
    thrusters.urdf_prefix: thruster
    thrusters.base_link: base_link
    robot_description: ''
    output.order: []              # driver order of thruster_setpoints/thruster_forces ([]: as above)
    # Operator fault setting s_i for HT1..HT4 (1 healthy, 0 dead); in force: the element-wise
    # minimum of this and the last thruster_faults message. The paper's trial: [0.0, 1.0, 1.0, 1.0]
    fault_bounds: [1.0, 1.0, 1.0, 1.0]
    # Axes of wrench_cmd / wrench_achieved. frd: the paper's body axes (x forward, y starboard,
    # z down). flu: ROS REP-103 base_link (x forward, y left, z up); a controller publishing in
    # base_link NEEDS flu, or its sway and yaw commands are sign-flipped (tau_Y = -force.y,
    # tau_N = -torque.z).
    body_frame: frd
    # Wrench normalisation: tau_X = force.x / force_scale, tau_Y = force.y / force_scale,
    # tau_N = torque.z / torque_scale. 1.0: wrench_cmd is already the normalised tau.
    force_scale: 1.0        # [1e-9, 1e9]
    torque_scale: 1.0       # [1e-9, 1e9]
    # Output stage (paper step 4)
    directions: [1, 1, 1, 1]              # -1 for a thruster wired or mounted reversed
    reverse_ratio: [1.0, 1.0, 1.0, 1.0]   # paper's vehicle only: max reverse / max forward thrust
    thrust_exponent: 1.0    # 1: setpoint linear in thrust; 2: setpoint ~ propeller speed
    full_scale: 100         # setpoints in -full_scale..+full_scale
    # Watchdog: no wrench_cmd for this long (s) -> zero setpoints once + WARN; 0 disables;
    # otherwise at least 0.001
    input_timeout: 0.5
    publish_tuning: true    # thruster_demands (u) and wrench_achieved (B u)
    diagnostic_period: 1.0  # s between /diagnostics messages (start-up only)
    batch_outputs: false    # a backlog's outputs together after it (start-up only; replay_bag)
    # QoS (start-up only). wrench_cmd is best effort so that best-effort and reliable
    # publishers both match; the fault topics are fixed at reliable + transient local.
    qos_overrides:
      /wrench_cmd:
        subscription:
          reliability: best_effort
          history: keep_last
          depth: 10
      /thruster_setpoints:
        publisher:
          reliability: reliable
          history: keep_last
          depth: 10
