"""Fleet rules: keys, messages, seals, leases and the other rules every member applies (Python 3.8, no numpy: the car imports them)."""
