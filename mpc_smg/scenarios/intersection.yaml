# The paper's intersection: two robots from rest on crossing 0.4 m corridors.
name: intersection
dt: 0.2                 # s
duration: 18.0          # s
limits: {v_max: 0.3, a_max: 0.1, omega_max: 0.5}     # m/s, m/s^2, rad/s
goal_tolerance: {position: 0.05, speed: 0.05}        # m, m/s
obstacles:              # walls x = +-0.3 and y = +-0.3 for 0.3 <= |coord| <= 1.0; corners once
  - {circle: {center: [0.3, 0.3], radius: 0.1}}
  - {circle: {center: [0.3, 0.4], radius: 0.1}}
  - {circle: {center: [0.3, 0.5], radius: 0.1}}
  - {circle: {center: [0.3, 0.6], radius: 0.1}}
  - {circle: {center: [0.3, 0.7], radius: 0.1}}
  - {circle: {center: [0.3, 0.8], radius: 0.1}}
  - {circle: {center: [0.3, 0.9], radius: 0.1}}
  - {circle: {center: [0.3, 1.0], radius: 0.1}}
  - {circle: {center: [0.3, -0.3], radius: 0.1}}
  - {circle: {center: [0.3, -0.4], radius: 0.1}}
  - {circle: {center: [0.3, -0.5], radius: 0.1}}
  - {circle: {center: [0.3, -0.6], radius: 0.1}}
  - {circle: {center: [0.3, -0.7], radius: 0.1}}
  - {circle: {center: [0.3, -0.8], radius: 0.1}}
  - {circle: {center: [0.3, -0.9], radius: 0.1}}
  - {circle: {center: [0.3, -1.0], radius: 0.1}}
  - {circle: {center: [-0.3, 0.3], radius: 0.1}}
  - {circle: {center: [-0.3, 0.4], radius: 0.1}}
  - {circle: {center: [-0.3, 0.5], radius: 0.1}}
  - {circle: {center: [-0.3, 0.6], radius: 0.1}}
  - {circle: {center: [-0.3, 0.7], radius: 0.1}}
  - {circle: {center: [-0.3, 0.8], radius: 0.1}}
  - {circle: {center: [-0.3, 0.9], radius: 0.1}}
  - {circle: {center: [-0.3, 1.0], radius: 0.1}}
  - {circle: {center: [-0.3, -0.3], radius: 0.1}}
  - {circle: {center: [-0.3, -0.4], radius: 0.1}}
  - {circle: {center: [-0.3, -0.5], radius: 0.1}}
  - {circle: {center: [-0.3, -0.6], radius: 0.1}}
  - {circle: {center: [-0.3, -0.7], radius: 0.1}}
  - {circle: {center: [-0.3, -0.8], radius: 0.1}}
  - {circle: {center: [-0.3, -0.9], radius: 0.1}}
  - {circle: {center: [-0.3, -1.0], radius: 0.1}}
  - {circle: {center: [0.4, 0.3], radius: 0.1}}
  - {circle: {center: [0.5, 0.3], radius: 0.1}}
  - {circle: {center: [0.6, 0.3], radius: 0.1}}
  - {circle: {center: [0.7, 0.3], radius: 0.1}}
  - {circle: {center: [0.8, 0.3], radius: 0.1}}
  - {circle: {center: [0.9, 0.3], radius: 0.1}}
  - {circle: {center: [1.0, 0.3], radius: 0.1}}
  - {circle: {center: [-0.4, 0.3], radius: 0.1}}
  - {circle: {center: [-0.5, 0.3], radius: 0.1}}
  - {circle: {center: [-0.6, 0.3], radius: 0.1}}
  - {circle: {center: [-0.7, 0.3], radius: 0.1}}
  - {circle: {center: [-0.8, 0.3], radius: 0.1}}
  - {circle: {center: [-0.9, 0.3], radius: 0.1}}
  - {circle: {center: [-1.0, 0.3], radius: 0.1}}
  - {circle: {center: [0.4, -0.3], radius: 0.1}}
  - {circle: {center: [0.5, -0.3], radius: 0.1}}
  - {circle: {center: [0.6, -0.3], radius: 0.1}}
  - {circle: {center: [0.7, -0.3], radius: 0.1}}
  - {circle: {center: [0.8, -0.3], radius: 0.1}}
  - {circle: {center: [0.9, -0.3], radius: 0.1}}
  - {circle: {center: [1.0, -0.3], radius: 0.1}}
  - {circle: {center: [-0.4, -0.3], radius: 0.1}}
  - {circle: {center: [-0.5, -0.3], radius: 0.1}}
  - {circle: {center: [-0.6, -0.3], radius: 0.1}}
  - {circle: {center: [-0.7, -0.3], radius: 0.1}}
  - {circle: {center: [-0.8, -0.3], radius: 0.1}}
  - {circle: {center: [-0.9, -0.3], radius: 0.1}}
  - {circle: {center: [-1.0, -0.3], radius: 0.1}}
agents:
  - {start: {x: 0.0, y: -1.0, theta: 1.5707963267948966, v: 0.0}, goal: [0.0, 1.0],
     radius: 0.1}
  - {start: {x: -1.0, y: 0.0, theta: 0.0, v: 0.0}, goal: [1.0, 0.0], radius: 0.1}
