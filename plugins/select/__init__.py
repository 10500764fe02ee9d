"""Frame selection: which frames of the capture the later stages use (``selector.*``)."""
