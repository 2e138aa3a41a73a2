"""AE-GDN grasp detection without ROS.

Modules: ``model`` (the network), ``complexity`` (parameters and MACs), ``checkpoint`` (safe weights),
``grasp`` (records), ``geometry`` (rectangles, IoU, success test), ``camera`` (pixel → camera → robot),
``preprocess`` and ``postprocess`` (maps ↔ grasps), ``targets`` and ``loss`` (training), ``datasets``,
``cli`` (the ``aegdn`` command). Nothing here imports ROS.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
