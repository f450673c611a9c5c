"""Camera geometry both the digital twin and the pipeline use (needs numpy; import the submodules)."""
