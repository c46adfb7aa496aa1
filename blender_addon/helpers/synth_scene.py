"""The sample's surroundings for the synthetic-data worker (``synth_render.py``): the ground and
clutter materials, the background (procedural ground, an image, an HDRI), clutter and lights.

A mixin of ``synth_render.Renderer``, kept apart so that the worker reads by task; it uses the
renderer's ``scene``, ``world`` and ``_new``.
"""

from __future__ import annotations

import math

import bpy
import numpy as np
from mathutils import Vector


def _direction(el_deg, az_deg):
    el, az = math.radians(el_deg), math.radians(az_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


class SceneDressing:
    """Materials, background, clutter and lights of one sample (methods of the renderer)."""

    def _ground_material(self):
        mat = bpy.data.materials.new("scant_ground")
        nt = mat.node_tree
        noise = nt.nodes.new("ShaderNodeTexNoise")
        noise.inputs["Detail"].default_value = 3.0
        ramp = nt.nodes.new("ShaderNodeValToRGB")
        bsdf = nt.nodes["Principled BSDF"]
        nt.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
        nt.links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
        bsdf.inputs["Roughness"].default_value = 0.9
        self._ground_nodes = (noise, ramp)
        return mat

    def _clutter_material(self):
        mat = bpy.data.materials.new("scant_clutter")
        nt = mat.node_tree
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_type = "OBJECT"
        attr.attribute_name = "scant_colour"
        nt.links.new(attr.outputs["Color"], nt.nodes["Principled BSDF"].inputs["Base Color"])
        nt.nodes["Principled BSDF"].inputs["Roughness"].default_value = 0.8
        return mat

    def _background(self, p: dict, L: float):
        bg = p["background"]
        nt = self.world.node_tree
        nodes = nt.nodes
        back = nodes["Background"]
        for n in [n for n in nodes if n.name.startswith("scant_env")]:
            nodes.remove(n)
        amb = p["lights"]["ambient"]
        back.inputs["Color"].default_value = (0.6 * amb, 0.65 * amb, 0.75 * amb, 1)
        back.inputs["Strength"].default_value = 1.0
        for lk in list(back.inputs["Color"].links):
            nt.links.remove(lk)
        bpy.ops.mesh.primitive_plane_add(size=60 * L)
        ground = bpy.context.active_object
        self.made.append(ground)
        if bg["kind"] == "hdri":
            env = nodes.new("ShaderNodeTexEnvironment")
            env.name = "scant_env"
            env.image = bpy.data.images.load(bg["path"], check_existing=True)
            mapping = nodes.new("ShaderNodeMapping")
            mapping.name = "scant_env_map"
            mapping.inputs["Rotation"].default_value = (0, 0, math.radians(bg["rotation_deg"]))
            coord = nodes.new("ShaderNodeTexCoord")
            coord.name = "scant_env_coord"
            nt.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
            nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
            nt.links.new(env.outputs["Color"], back.inputs["Color"])
            back.inputs["Strength"].default_value = bg["strength"]
            bg_for_ground = {"kind": "procedural", "hue": 0.1, "saturation": 0.3, "value": 0.4, "noise_scale": 1.0,
                             "contrast": 0.5}
        else:
            bg_for_ground = bg
        if bg_for_ground["kind"] == "image":
            if self.image_mat is None:
                self.image_mat = bpy.data.materials.new("scant_ground_image")
                nt = self.image_mat.node_tree
                tex = nt.nodes.new("ShaderNodeTexImage")
                tex.name = "scant_image"
                nt.links.new(tex.outputs["Color"], nt.nodes["Principled BSDF"].inputs["Base Color"])
            tex = self.image_mat.node_tree.nodes["scant_image"]
            tex.image = bpy.data.images.load(bg["path"], check_existing=True)
            ground.data.materials.append(self.image_mat)
            rep = 60 * L / bg["tile_mm"]
            for loop in ground.data.uv_layers.active.data:
                loop.uv = (loop.uv[0] * rep, loop.uv[1] * rep)
            ground.rotation_euler = (0, 0, math.radians(bg["rotation_deg"]))
        else:
            g = bg_for_ground
            noise, ramp = self._ground_nodes
            noise.inputs["Scale"].default_value = g["noise_scale"]
            import colorsys

            lo = colorsys.hsv_to_rgb(g["hue"], g["saturation"], g["value"] * (1 - g["contrast"]))
            hi = colorsys.hsv_to_rgb(g["hue"], g["saturation"], g["value"])
            ramp.color_ramp.elements[0].color = (*lo, 1)
            ramp.color_ramp.elements[1].color = (*hi, 1)
            ground.data.materials.append(self.ground_mat)

    def _clutter(self, p: dict):
        out = []
        for c in p["clutter"]:
            s = c["size_mm"]
            if c["kind"] == "pebble":
                bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0)
                obj = bpy.context.active_object
                obj.scale = (s, 0.7 * s, 0.45 * s)
                obj.location = (*c["position"], 0.2 * s)
            else:
                bpy.ops.mesh.primitive_cylinder_add(vertices=8, radius=0.08 * s, depth=4 * s)
                obj = bpy.context.active_object
                obj.rotation_euler = (math.pi / 2, 0, 0)
                obj.location = (*c["position"], 0.08 * s)
            obj.rotation_euler[2] = math.radians(c["yaw_deg"])
            obj["scant_colour"] = list(c["colour"])
            obj.data.materials.append(self.clutter_mat)
            self.made.append(obj)
            out.append(obj)
        return out

    def _lights(self, p: dict, centre: np.ndarray):
        sun = p["lights"]["sun"]
        ld = bpy.data.lights.new("scant_sun", "SUN")
        ld.energy = sun["strength"]
        ld.color = sun["colour"]
        ld.angle = math.radians(sun["angle_deg"])
        obj = self._new(bpy.data.objects.new("scant_sun", ld))
        d = _direction(sun["elevation_deg"], sun["azimuth_deg"])
        obj.rotation_euler = Vector(d).to_track_quat("Z", "Y").to_euler()
        area = p["lights"]["area"]
        if area:
            ad = bpy.data.lights.new("scant_area", "AREA")
            ad.energy = area["power_w"]
            ad.size = area["size_mm"]
            obj = self._new(bpy.data.objects.new("scant_area", ad))
            d = _direction(area["elevation_deg"], area["azimuth_deg"])
            obj.location = Vector(centre + area["distance_mm"] * d)
            obj.rotation_euler = Vector(d).to_track_quat("Z", "Y").to_euler()
