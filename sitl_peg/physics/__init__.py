"""Vehicle physics: 6-DoF quadrotor rigid body, rotors with motor lag, ground contact (pure numerics)."""

from sitl_peg.physics.quadrotor import QuadrotorPhysics, RigidBodyState

__all__ = ["QuadrotorPhysics", "RigidBodyState"]
