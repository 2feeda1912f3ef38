"""Synthetic rooms with exact ground truth: ``planarrecon synth``.

A seed fixes everything: a procedural room, a handheld camera path through it, the
exact ground truth and the rendered frames (same seed, same files).

* ``layout``: the room as pure numpy data: a rectangular or L-shaped shell (3-8 m
  across, 2.3-3.5 m high) with door and window recesses (a hole or notch in the wall
  plus jambs, soffit, sill and back face, each its own plane instance); furniture made
  of planar parts (tables, desks, shelves, cabinets, beds, steps, wedges, boxes, books,
  laptops, wall panels, picture frames); non-planar clutter (spheres, blobs, vases,
  cans, plants, round legs; plane id 0); lights, exposure, materials. Every planar
  face of every object is its own plane instance (PlaneRCNN's definition).
* ``materials``: random materials as data (procedural noise / voronoi / brick /
  checker / wave shader textures, numpy-generated image textures, near-textureless
  paint, glowing window panes).
* ``trajectory``: a phone-like walk (spline through free-space waypoints, 1.2-1.7 m eye
  height, smooth yaw / pitch towards look-at points, small roll, hand shake), clear
  of walls and of every furniture footprint.
* ``raycast``: exact depth, plane ids and normals per pixel centre (numpy); the
  ground truth every frame is written from.
* ``render_blender``: the colour frames through bpy (Cycles on the CPU, few samples +
  OpenImageDenoise; optional camera motion blur); bpy is imported inside functions.
  ``preview`` renders a textured albedo image with numpy when Blender is not wanted.
* ``noise``: structured-light depth noise (depth-dependent Gaussian, disparity
  quantisation, holes at grazing angles, depth edges and random dropouts) and
  colour sensor noise.
* ``gt`` / ``scene_mesh``: writers of the reference layout (color/, depth/, pose/,
  intrinsic/) and of gt/planes.json, gt/mesh.ply and gt/instance/N.png.
* ``generate.synthesize`` runs it all; ``command`` is the CLI.

Conventions: world z up, metres, floor at z = 0; poses camera-to-world with OpenCV
camera axes; pixel (col, row) has its centre at image coordinates (col + 0.5, row + 0.5).
"""
