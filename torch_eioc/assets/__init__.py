"""URDF assets shipped with torch_eioc (kinematic chains only, no meshes)."""
