"""One module per CLI stage (its driver and its work), plus ``common`` for what stages share."""
