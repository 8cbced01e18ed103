"""The plant: the MJCF model and its index arrays (`model`), the one function that varies it
(`scenario`), centroidal dynamics (`dynamics`), the mixed-coordinate equation of motion
(`mixed`), the contact forces read back from MJX (`contacts`) and the MJX stage the closed
loop runs in its own form (`physics`). Imports nothing above it."""
