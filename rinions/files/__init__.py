"""Motion files: BVH (read, write, recorder), positions files (JText, generic), the viewer's target
animation, and the bundled demo motion (``data/``)."""
