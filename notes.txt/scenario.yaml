name: doorway
dt: 0.2
duration: 18.0
limits:
  v_max: 0.3
  a_max: 0.1
  omega_max: 0.5
goal_tolerance:
  position: 0.05
  speed: 0.05
obstacles:
- circle:
    center:
    - 1.0
    - 0.25
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.35
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.45
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.55
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.65
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.75
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.85
    radius: 0.1
- circle:
    center:
    - 1.0
    - 0.95
    radius: 0.1
- circle:
    center:
    - 1.0
    - 1.05
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.25
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.35
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.45
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.55
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.65
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.75
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.85
    radius: 0.1
- circle:
    center:
    - 1.0
    - -0.95
    radius: 0.1
- circle:
    center:
    - 1.0
    - -1.05
    radius: 0.1
agents:
- start:
    x: -1.0
    y: 0.5
    theta: -0.21336864215180798
    v: 0.3
  goal:
  - 2.0
  - -0.15
  radius: 0.1
  via:
  - - 1.0
    - 0.0
- start:
    x: -1.0
    y: -0.5
    theta: 0.21336864215180798
    v: 0.3
  goal:
  - 2.0
  - 0.15
  radius: 0.1
  via:
  - - 1.0
    - 0.0
