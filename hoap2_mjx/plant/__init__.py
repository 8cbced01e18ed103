"""The plant: the MJCF model and its index arrays (`model`), the one function that varies it
(`scenario`), centroidal dynamics (`dynamics`), the mixed-coordinate equation of motion
(`mixed`) and the contact forces read back from MJX (`contacts`). Imports nothing above it."""
