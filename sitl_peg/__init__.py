"""sitl-peg: software-in-the-loop game-theoretic pursuit-evasion between UAVs.

Layers (each one obvious place): physics, autopilot, link (MAVLink edge of a vehicle), guidance (pure
numerics), game (volume and scoring, pure logic), orchestrator (asyncio + MAVSDK edge), recorder (MCAP),
replay (Rerun), bench.

Conventions used everywhere: inertial frame NED (x north, y east, z down) in metres; body frame FRD;
quaternions are unit quaternions ordered (w, x, y, z) rotating body vectors into NED; angles in radians
unless a name says ``_deg``; times in seconds of *simulated* time unless a name says ``wall``.
"""

__version__ = "0.1.0"
