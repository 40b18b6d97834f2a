"""Process-level plumbing: the one atomic writer, the --device check, thread counts, SIGTERM, the error type bad input raises."""
