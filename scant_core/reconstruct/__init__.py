"""Reconstruction on the CPU: visual hull, clean-up, UV atlas and texture, exports."""
