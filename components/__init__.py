"""objservo's processes: each subfolder holds one component, its pure core and its thin node."""
