# Servo calibration of a Model-O (three servos: the thumb and the two fingers opposing it). It is
# the emulator's hand with `handplan hand emulate --hand model_o`. Write your own hand's with
# `handplan hand calibrate --hand model_o --port PORT --out FILE`.
# Normalized actuator angle (0 open, 1 closed) from encoder ticks:
#   direction +1: (ticks - min_ticks) / (max_ticks - min_ticks)
#   direction -1: (max_ticks - ticks) / (max_ticks - min_ticks)
name: model_o-default
hand: model_o             # simulator preset this hand resembles (what the emulator simulates)
actuators:
  - id: 1                 # actuator 1: the thumb (+x)
    direction: 1
    min_ticks: 400
    max_ticks: 3700
  - id: 2                 # actuator 2: the front finger of the pair (-x, mirrored servo)
    direction: -1
    min_ticks: 400
    max_ticks: 3700
  - id: 3                 # actuator 3: the back finger of the pair (-x, mirrored servo)
    direction: -1
    min_ticks: 400
    max_ticks: 3700
unit_angle: 0.00035       # λ: normalized move per unit action per 10 Hz step
open_angle: 0.3           # the angle reset() opens to (tendons just taut)
grasp_load: 100.0         # grasp() closes each actuator until |load| reaches this
grasp_step: 0.004         # normalized closing per grasp tick
grasp_period: 0.1         # s per grasp tick
load_per_unit: 1.0        # RUM load units per Present Current unit (2.69 mA); measure on your hand
