"""The web debugger's parts that run without a browser: the per-tab state and view options
(`state`) and the pure frame model (`drawables`: what one frame draws, where, in which
colour, with which labels). `spn_viz.ui` is the viser front end around them."""
