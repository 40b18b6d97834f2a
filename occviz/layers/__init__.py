"""The viewer-neutral description of one frame (FrameLayers) and the one vocabulary of layer names."""
