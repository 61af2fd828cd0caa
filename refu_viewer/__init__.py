"""refu-view, the Viser debug viewer for ReFu reconstructions (issue 7).

Load an image, orbit a live volume-rendered view of the initial or fusion field, toggle the initial,
refined and fused meshes, look at the gammas and the warp, and scrub the occupancy threshold, in a
browser. Modules in data-flow order: ``camera`` (browser camera -> rays in refu's world), ``frames`` (a
field rendered through those rays, exactly or from the cached grids), ``worker`` (the one latest-wins
loop every background job runs on), ``render_loop`` (a browser's preview-then-full render worker),
``samples`` and ``jobs`` (inputs and background reconstructions), ``scene`` and ``panels`` (what Viser
shows), ``state`` (the reconstruction on screen: a frozen record, swapped in whole by its one owner),
``app`` (the wiring; meshes at another threshold come from the reconstruction's
``refu.extraction.surfaces.Surfaces``, which picks the cached or the field-query route itself),
``cli`` (``refu-view``) and ``snapshot`` (headless-Chromium screenshots); around them ``access`` (Host,
Origin and token checks on every request), ``viser_patches`` (upload acks to the uploader only) and
``memory`` (heap trimming). The viewer uses only refu's public API; refu never imports it.
"""
