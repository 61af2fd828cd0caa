"""refu-view, the Viser debug viewer for ReFu reconstructions (issue 7: not built yet).

This package only reserves the name in the distribution; it has no entry point until the viewer exists.
"""
