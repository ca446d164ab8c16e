# Servo calibration of a Model T42 (the default; it is also the emulator's hand).
# Write your own hand's with `handplan hand calibrate --port PORT --out FILE`.
# Normalized actuator angle (0 open, 1 closed) from encoder ticks:
#   direction +1: (ticks - min_ticks) / (max_ticks - min_ticks)
#   direction -1: (max_ticks - ticks) / (max_ticks - min_ticks)
name: t42-default
hand: blue                # simulator preset this hand resembles (what the emulator simulates)
actuators:
  - id: 1                 # actuator 1: the +x finger
    direction: 1
    min_ticks: 400
    max_ticks: 3700
  - id: 2                 # actuator 2: the -x finger (mirrored servo)
    direction: -1
    min_ticks: 400
    max_ticks: 3700
unit_angle: 0.00035       # λ: normalized move per unit action per 10 Hz step
open_angle: 0.3           # the angle reset() opens to (tendons just taut)
grasp_load: 100.0         # grasp() closes each actuator until |load| reaches this
grasp_step: 0.004         # normalized closing per grasp tick
grasp_period: 0.1         # s per grasp tick
load_per_unit: 1.0        # RUM load units per Present Current unit (2.69 mA); measure on your hand
