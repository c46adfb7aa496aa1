"""Post-processing on Blender data: plain functions the operators and the tests call."""
