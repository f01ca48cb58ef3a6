"""The thesis' experiments as plans a daemon runs (`hammer experiment`)."""
