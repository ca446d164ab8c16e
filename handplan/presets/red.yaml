# The "red" Model T42: a second print of the same design. It differs from
# blue the way two printed copies do: springs a few % off (and not equal on
# the two fingers), link lengths within 2 %, grippier pads, a slightly longer
# tendon path. Same units and fields as blue.yaml.
name: red
base_separation: 62.6
palm_center: [30.0, 25.0]
actuator_travel: 41.5
unit_angle: 0.00035
open_angle: 0.3              # normalized actuator angle of the open hand (tendons just taut)
actuator_limits: [0.02, 0.9]
load_scale: 0.026
max_load: 280.0
grasp_load: 100.0
grasp_height: 81.0
object_density: 0.00004
object_friction: 0.9
gravity: [0.0, 9810.0]
substeps: 20
solver_iterations: 15
drop_no_contact_steps: 3
fingers:
  - proximal_length: 63.4
    distal_length: 47.3
    link_width: 14.2
    link_mass: [0.0155, 0.0102]
    stiffness: [16200.0, 28800.0]
    damping: [1500.0, 1000.0]
    rest_angles: [-0.13, 0.02]
    joint_limits: [[-0.4, 1.7], [-0.05, 1.6]]
    tendon_radii: [10.0, 5.2]
    tendon_gain: 1900.0
    pad_friction: 1.3
    spool: 1.0
    tendon_friction: 0.0
  - proximal_length: 61.8
    distal_length: 48.6
    link_width: 14.1
    link_mass: [0.0148, 0.0099]
    stiffness: [14100.0, 31500.0]
    damping: [1500.0, 1000.0]
    rest_angles: [-0.17, 0.0]
    joint_limits: [[-0.4, 1.7], [-0.05, 1.6]]
    tendon_radii: [10.2, 5.0]
    tendon_gain: 2100.0
    pad_friction: 1.25
    spool: 1.0
    tendon_friction: 0.0
