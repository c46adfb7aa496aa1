"""Mesh post-processing geometry on arrays: the pin, measurements, rigging (the add-on edits with bmesh)."""
