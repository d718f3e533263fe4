"""The four nodes of the graph (CONTRACT §2). Each is a thin shell: parameters in, msg_adapters, one core call."""
