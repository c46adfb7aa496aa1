"""Small bpy helpers and scripts run inside Blender."""
