# A crowd of reactive agents: a differential-drive robot crosses a 12 m x 12 m plaza while
# eight agents driven by IR-SIM's RVO behaviour swap places across a circle of radius 4.5 m
# around its centre and back ('loop'); they see the robot and avoid it as they avoid each
# other. RVO's reciprocity assumption holds between the agents.
world:
  height: 12
  width: 12
  step_time: 0.1
  sample_time: 0.1
  collision_mode: unobstructed_obstacles

robot:
  - kinematics: {name: diff}
    shape: {name: circle, radius: 0.3}
    state: [0.5, 6.0, 0]
    goal: [11.5, 6.0, 0]
    goal_threshold: 0.3
    vel_max: [1.2, 2.0]
    vel_min: [-1.2, -2.0]
    color: royalblue
    plot: {show_trajectory: true, show_goal: true}

obstacle:
  - number: 8
    kinematics: {name: omni}
    shape: {name: circle, radius: 0.3}
    behavior: {name: rvo, vxmax: 0.8, vymax: 0.8, acce: 1.0, factor: 1.0, loop: true}
    vel_max: [0.8, 0.8]
    vel_min: [-0.8, -0.8]
    distribution: {name: manual}
    # on the circle of radius 4.5 m around (6, 6) at 22.5 + 45 k degrees; goals opposite
    state: [[10.157, 7.722, 0], [7.722, 10.157, 0], [4.278, 10.157, 0], [1.843, 7.722, 0],
            [1.843, 4.278, 0], [4.278, 1.843, 0], [7.722, 1.843, 0], [10.157, 4.278, 0]]
    goal: [[1.843, 4.278, 0], [4.278, 1.843, 0], [7.722, 1.843, 0], [10.157, 4.278, 0],
           [10.157, 7.722, 0], [7.722, 10.157, 0], [4.278, 10.157, 0], [1.843, 7.722, 0]]
    color: darkorange

custom:
  time_limit: 60
  description: a crowd of reactive RVO agents (differential-drive robot)
