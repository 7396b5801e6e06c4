"""Rerun recording of flights (.rrd files, optional live viewer)."""

from flightstack.record.blueprint import default_blueprint
from flightstack.record.meshes import MeshError, TriangleMesh, hull_mesh, polytope_mesh
from flightstack.record.recorder import TIMELINE, FlightRecorder, quat_wxyz_to_xyzw

__all__ = ["TIMELINE", "FlightRecorder", "MeshError", "TriangleMesh", "default_blueprint", "hull_mesh",
           "polytope_mesh", "quat_wxyz_to_xyzw"]
