"""The hardware-in-the-loop application: planning, timing and running CT scans on the arm."""
