"""`objservo launch`: run a launch description's processes, with prefixes, restarts and one stop."""
