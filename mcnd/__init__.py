"""mcnd: multi-agent collaborative neural RGB-D SLAM."""

__version__ = "0.1.0"
