"""ROS 2 nodes of the AE-GDN suite; each node converts messages and calls ``aegdn_core``."""

__all__: list[str] = []
