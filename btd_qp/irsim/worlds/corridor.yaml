# A corridor with oncoming traffic: an omnidirectional robot drives the length of a 24 m long,
# 4 m wide corridor (closed behind the robot, open at the far end) against four non-reactive
# walkers coming the other way in lanes on either side of the middle (IR-SIM 'dash'), each
# within the sum of the radii of the robot's straight route, so every one must be dodged; they
# leave through the wall behind the robot (IR-SIM lets obstacles pass through obstacles in
# collision_mode unobstructed_obstacles). The walkers ignore the robot: RVO's reciprocity
# assumption does not hold here.
world:
  height: 4
  width: 24
  step_time: 0.1
  sample_time: 0.1
  collision_mode: unobstructed_obstacles

robot:
  - kinematics: {name: omni}
    shape: {name: circle, radius: 0.3}
    state: [1.0, 2.0, 0]
    goal: [23.0, 2.0, 0]
    goal_threshold: 0.3
    vel_max: [1.2, 1.2]
    vel_min: [-1.2, -1.2]
    color: royalblue
    plot: {show_trajectory: true, show_goal: true}

obstacle:
  - number: 4
    kinematics: {name: omni}
    shape: {name: circle, radius: 0.35}
    behavior: {name: dash}
    distribution: {name: manual}
    state: [[9.0, 1.5, 0], [14.0, 2.6, 0], [19.0, 1.3, 0], [24.0, 2.8, 0]]
    goal: [[-1.0, 1.5, 0], [-1.0, 2.6, 0], [-1.0, 1.3, 0], [-1.0, 2.8, 0]]
    vel_max: [[0.7, 0.7], [0.7, 0.7], [0.6, 0.6], [0.7, 0.7]]
    vel_min: [[-0.7, -0.7], [-0.7, -0.7], [-0.6, -0.6], [-0.7, -0.7]]
    color: darkorange

  - shape: {name: linestring, vertices: [[24, 0], [0, 0], [0, 4], [24, 4]]}   # closed behind the robot
    state: [0, 0, 0]
    color: black

custom:
  time_limit: 60
  description: a corridor with oncoming traffic (omnidirectional robot, non-reactive dash walkers)
  # Planner settings of this world (btd-qp reads them; IR-SIM ignores 'custom'; docs/irsim.md
  # section 7). A stronger FIRAS gain (the preset's 0.5 N m^3): in a 4 m corridor the walls
  # must push the robot back to the middle after each dodge, or it meets the next walker on
  # the narrow side between that walker and the wall. At 0.8 m from a wall the preset pushes
  # 0.6 N, a fifth of a close walker's capped 3 N; with 3.0 the wall reaches the cap there.
  # The simulation preset's field displacement (3 iterations, T_d = 1 s; the adapter's
  # default is 2 and 0.7 s) and no bending cost (the preset's turn_weight is 10, docs/pfp.md
  # section 5): walkers come head on and a dodge must clear a robot and a walker sideways
  # within about 2 s; nothing static stands in the robot's way here, and the omnidirectional
  # robot has no curvature limit to respect. With the bending cost 8 of 80 BTD-PFP runs
  # (run_seed(0, i), i < 80) collided with head-on walkers, none of them without it
  # (docs/irsim.md section 9); the staged walker of tests/test_irsim.py: minimum clearance
  # 0.085 m with it, 0.50 m without.
  planner:
    repulsive_gain: 3.0
    field_iterations: 3
    displacement_time: 1.0
    turn_weight: 0.0
