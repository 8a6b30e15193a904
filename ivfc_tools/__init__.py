"""ivfc: NOCS / IVFC / Ball map training data for GIVEPose-style category-level pose estimation."""
__version__ = "0.1.0"
