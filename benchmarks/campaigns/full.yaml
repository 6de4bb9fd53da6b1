# The full campaign (~180 trials): the grasp and approach sweeps of bench_reach / bench_grasp
# (every named target palm first, the wheel's three rim targets and the shifter grasped) and
# bench_sequences' seeded random click sequences, across camera noise and two resolutions,
# two seeds each.
name: full
axes:
  case:
    - {target: shifter_handle, mode: point}
    - {target: steering_wheel, mode: point}
    - {target: steering_wheel_hub, mode: point}
    - {target: steering_wheel_bottom, mode: point}
    - {target: steering_wheel_right_low, mode: point}
    - {target: dashboard, mode: point}
    - {target: right_knee, mode: point}
    - {target: steering_wheel, mode: wheel}
    - {target: steering_wheel_bottom, mode: wheel}
    - {target: steering_wheel_right_low, mode: wheel}
    - {target: shifter_handle, mode: handle}
    - {kind: sequence, sequence: 0, clicks: 4}
    - {kind: sequence, sequence: 1, clicks: 4}
    - {kind: sequence, sequence: 2, clicks: 4}
    - {kind: sequence, sequence: 3, clicks: 4}
  noise: [0.0, 1.5, 3.0]
  resolution: [640x360, 1024x544]
repeats: 2
max_retries: 2
