"""The viewer's loop: keyframes through occmodel's pipeline to FrameLayers to a sink; ranking (worst-N) and export are uses of it."""
