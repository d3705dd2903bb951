"""carpush services: processes and command-line tools, thin shells around ``carpush_common``."""
