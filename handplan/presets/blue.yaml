# The "blue" Model T42 (the hand most RUM data was recorded on), planar.
# Units: mm, kg, s; forces mN, torques mN·mm. Finger 0 is the -x finger
# (driven by actuator 2), finger 1 the +x finger (actuator 1).
name: blue
base_separation: 62.0        # mm between the two proximal joint axes
palm_center: [30.0, 25.0]    # hand-frame position (mm) of the point between the base joints
actuator_travel: 40.0        # mm of tendon pulled over the normalized actuator range [0, 1]
unit_angle: 0.00035          # λ: normalized actuator move per unit action per 10 Hz step
open_angle: 0.3              # normalized actuator angle of the open hand (tendons just taut)
actuator_limits: [0.02, 0.9] # normalized; leaving this range ends the episode, as on the real hand
load_scale: 0.025            # servo load units per mN of tendon force
max_load: 280.0              # a move above this |load| is a failure
grasp_load: 100.0            # grasp: close each actuator until |load| reaches this
grasp_height: 81.0           # mm above the palm centre where the object is offered
object_density: 0.00004      # kg per mm² of profile area (a ~30 mm thick PLA part)
object_friction: 0.9
gravity: [0.0, 9810.0]       # mm/s², hand frame; +y points out of the hand (hand facing down)
substeps: 20                 # physics steps per control step
solver_iterations: 15
drop_no_contact_steps: 3     # control steps a finger may lose contact before the object counts as dropped
fingers:
  - proximal_length: 62.5
    distal_length: 48.0
    link_width: 14.0
    link_mass: [0.015, 0.010]
    stiffness: [7500.0, 15000.0]   # K, proximal and distal joint (the reference's 1:2 ratio)
    damping: [1000.0, 700.0]
    rest_angles: [-0.15, 0.0]       # rad; negative proximal angle = splayed outward
    joint_limits: [[-1.2, 1.7], [-0.05, 1.6]]
    tendon_radii: [10.0, 5.0]       # R: tendon moment arms, the reference's [1, 0.5] distribution
    tendon_gain: 2000.0             # Q: mN per mm of tendon stretch
    pad_friction: 1.2
    spool: 1.0                      # tendon pulled per actuator move, relative to actuator_travel
    tendon_friction: 0.0             # mN: the tendon's friction in its guides (the servo's and the finger's forces differ by up to this)
  - proximal_length: 62.5
    distal_length: 48.0
    link_width: 14.0
    link_mass: [0.015, 0.010]
    stiffness: [7500.0, 15000.0]
    damping: [1000.0, 700.0]
    rest_angles: [-0.15, 0.0]
    joint_limits: [[-1.2, 1.7], [-0.05, 1.6]]
    tendon_radii: [10.0, 5.0]
    tendon_gain: 2000.0
    pad_friction: 1.2
    spool: 1.0
    tendon_friction: 0.0
