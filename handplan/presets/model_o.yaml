# The Yale OpenHand Model-O, planar: three tendon-driven, spring-jointed fingers seen from the side,
# two fingers on the -x side of the palm (side by side in depth: they pass each other in this plane)
# opposed by the thumb on the +x side. The fingers are the T42's (the same OpenHand finger design);
# the tendon model is the T42's: f_t = Q·phi, tau = R·f_t - K·q - damping. Units: mm, kg, s; forces
# mN, torques mN·mm. Fields as in blue.yaml; see the README's "Model-O" for what the planar model
# keeps and drops of the real hand.
name: model_o
finger_sides: [-1, 1, -1]    # finger 0: -x finger (front), finger 1: the thumb (+x), finger 2: -x finger (back)
actuator_fingers: [1, 0, 2]  # actuator 1 pulls the thumb, 2 the front finger, 3 the back finger
base_separation: 62.0        # mm between the thumb's proximal joint axis and the fingers'
palm_center: [30.0, 25.0]
actuator_travel: 40.0
unit_angle: 0.00035
open_angle: 0.3
actuator_limits: [0.02, 0.9]
load_scale: 0.025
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
