"""F103: joint_positions replaced by an HDF5 external link out of the folder."""

FAULT = "external_link"
