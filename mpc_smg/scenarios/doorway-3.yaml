# Three robots from the same side through the doorway's 0.3 m gap, one at a time.
name: doorway-3
dt: 0.2                 # s
duration: 30.0          # s: three robots need longer
limits: {v_max: 0.3, a_max: 0.1, omega_max: 0.5}     # m/s, m/s^2, rad/s
goal_tolerance: {position: 0.05, speed: 0.05}        # m, m/s
obstacles:              # x = 1.0, y = +-(0.25 + 0.1 k), k = 0..8
  - {circle: {center: [1.0, 0.25], radius: 0.1}}
  - {circle: {center: [1.0, 0.35], radius: 0.1}}
  - {circle: {center: [1.0, 0.45], radius: 0.1}}
  - {circle: {center: [1.0, 0.55], radius: 0.1}}
  - {circle: {center: [1.0, 0.65], radius: 0.1}}
  - {circle: {center: [1.0, 0.75], radius: 0.1}}
  - {circle: {center: [1.0, 0.85], radius: 0.1}}
  - {circle: {center: [1.0, 0.95], radius: 0.1}}
  - {circle: {center: [1.0, 1.05], radius: 0.1}}
  - {circle: {center: [1.0, -0.25], radius: 0.1}}
  - {circle: {center: [1.0, -0.35], radius: 0.1}}
  - {circle: {center: [1.0, -0.45], radius: 0.1}}
  - {circle: {center: [1.0, -0.55], radius: 0.1}}
  - {circle: {center: [1.0, -0.65], radius: 0.1}}
  - {circle: {center: [1.0, -0.75], radius: 0.1}}
  - {circle: {center: [1.0, -0.85], radius: 0.1}}
  - {circle: {center: [1.0, -0.95], radius: 0.1}}
  - {circle: {center: [1.0, -1.05], radius: 0.1}}
agents:
  - {start: {x: -1.0, y: 0.5, theta: facing_goal, v: 0.3}, goal: [2.0, -0.3],
     radius: 0.1, via: [[1.0, 0.0]]}
  - {start: {x: -1.0, y: -0.5, theta: facing_goal, v: 0.3}, goal: [2.0, 0.3],
     radius: 0.1, via: [[1.0, 0.0]]}
  - {start: {x: -1.6, y: 0.0, theta: facing_goal, v: 0.0}, goal: [2.4, 0.0],
     radius: 0.1, via: [[1.0, 0.0]]}
