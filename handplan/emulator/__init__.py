"""The real hand emulated: a Dynamixel Protocol 2.0 servo bus on a pseudo-terminal driving the
planar sim (`server.ServoEmulator`, `handplan hand emulate`), its servos (`servo`), the state it
publishes for other processes and the resets they ask of it (`state`, `reset`), the faults it can
inject (`faults`), and a synthetic camera rendering the sim's markers (`camera`).

The hardware package below never imports this one: a command picks the emulator's camera
(`--camera synthetic`) and reset (`--reset emulator`) and passes them in.
"""
