# Crossing traffic in a room: an omnidirectional robot crosses a 16 m x 10 m hall (walls along
# the top and the bottom, open at both ends) through five lanes of non-reactive traffic that
# shuttles up and down at 0.35-0.8 m/s (IR-SIM 'dash' with 'loop'), past a square pillar next
# to the straight route. The traffic ignores the robot: RVO's reciprocity assumption does not
# hold here.
world:
  height: 10
  width: 16
  step_time: 0.1
  sample_time: 0.1
  collision_mode: unobstructed_obstacles   # the robot stops on contact; traffic passes through itself

robot:
  - kinematics: {name: omni}
    shape: {name: circle, radius: 0.3}
    state: [1.0, 5.0, 0]
    goal: [15.0, 5.0, 0]
    goal_threshold: 0.3
    vel_max: [1.2, 1.2]
    vel_min: [-1.2, -1.2]
    color: royalblue
    plot: {show_trajectory: true, show_goal: true}

obstacle:
  - number: 5
    kinematics: {name: omni}
    shape: {name: circle, radius: 0.4}
    behavior: {name: dash, loop: true}
    distribution: {name: manual}
    # phased so that each crosses the straight route (y = 5) when a robot crossing the hall at
    # 1.1 m/s reaches its lane; then each shuttles between its start and its goal ('loop')
    state: [[3.5, 3.2, 0], [5.5, 7.5, 0], [9.5, 1.2, 0], [11.5, 8.8, 0], [13.5, 1.0, 0]]
    goal: [[3.5, 9.0, 0], [5.5, 1.0, 0], [9.5, 9.0, 0], [11.5, 1.0, 0], [13.5, 9.0, 0]]
    vel_max: [[0.8, 0.8], [0.6, 0.6], [0.5, 0.5], [0.4, 0.4], [0.35, 0.35]]
    vel_min: [[-0.8, -0.8], [-0.6, -0.6], [-0.5, -0.5], [-0.4, -0.4], [-0.35, -0.35]]
    color: darkorange

  - shape: {name: rectangle, length: 0.8, width: 0.8}   # a pillar just above the straight route
    state: [7.5, 5.5, 0]
    color: dimgray

  - shape: {name: linestring, vertices: [[0, 0], [16, 0]]}
    state: [0, 0, 0]
    color: black
  - shape: {name: linestring, vertices: [[0, 10], [16, 10]]}
    state: [0, 0, 0]
    color: black

custom:
  time_limit: 60
  description: crossing traffic in a room (omnidirectional robot, non-reactive dash traffic, a pillar)
