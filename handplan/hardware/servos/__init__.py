"""The servo side of the real hand: Dynamixel Protocol 2.0 packets (`protocol`), the XM430 control
table (`control_table`), the bus (`bus`) with its exclusive port lock (`port_lock`), the release
guardian process (`release_guardian`), and the map from each servo's encoder ticks to the actuator angle
with its per-hand YAML file (`ticks`; the procedure that finds it drives the hand:
`handplan.hardware.find_ticks`)."""
