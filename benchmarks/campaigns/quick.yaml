# The quick campaign: 8 scripted reaches at 320x176 (README, CI): four cases (a point on the
# shifter and on the hub, a wheel grasp, a handle grasp) at two camera noise levels.
name: quick
base:
  resolution: 320x176
axes:
  case:
    - {target: shifter_handle, mode: point}
    - {target: steering_wheel_hub, mode: point}
    - {target: steering_wheel, mode: wheel}
    - {target: shifter_handle, mode: handle}
  noise: [0.0, 3.0]
max_retries: 2
