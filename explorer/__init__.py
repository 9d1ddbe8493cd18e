"""Explorer robot: mineral perception (See, Locate, Track, Model, Plan) and the handover."""

__version__ = "0.1.0"
