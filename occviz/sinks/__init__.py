"""One sink per backend: each turns FrameLayers into that backend's calls."""
