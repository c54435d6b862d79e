"""The capture service: the action stream of the demonstrations."""
