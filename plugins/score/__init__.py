"""Frame scoring: how well each aligned frame agrees with the reference (``scorer.*``)."""
