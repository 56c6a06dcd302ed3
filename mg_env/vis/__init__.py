"""Pictures of grasps and objects, all in one place.

- render.py: shaded OpenGL renders (moderngl, headless) of a hand, an object and their contacts,
  and the colour tables every other picture takes its colours from;
- plots.py: `save_grasp_png` and `render_grasp_rgb` (what `env.render()` returns): shaded renders,
  or matplotlib point pictures where no OpenGL context can be made;
- animation.py: a GIF of one recorded grasp trial;
- objects.py: matplotlib pictures of assets, faces coloured by part;
- viewer/: a static, offline HTML site of grasps (`python -m mg_env.vis.viewer`).

Nothing is imported here, so `import mg_env` stays free of matplotlib and moderngl.
"""
