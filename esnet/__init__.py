"""esnet."""
