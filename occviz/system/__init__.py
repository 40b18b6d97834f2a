"""Operating-system plumbing: child processes that end with occviz, ports, file names from data, output preflight."""
