"""VFA: drive any 3D face mesh from an RGBD video (Versatile Face Animator, ACM MM 2023)."""

__version__ = "0.1.0"
