"""Metric calibration from images of a planar dot target (thesis section 3.4, eq. 19-23).

Modules, in pipeline order: `targets` (detections, grid indexing, the dot locator's settings),
`dot_locator` (the ETC locator of dot-target images) and `dot_centroid` (its re-centred centroids),
`start` (start values), `fit` (parameter vector and least-squares problem), `calibrate`
(`calibrate_metric`: the staged robust fit), `report` (result, residuals, coverage warnings),
`plots`.  Synthetic dot-target observations are in `plen_driver.synth.targets`.

numpy/scipy only (no rclpy).  The pipeline, per target image:

1. The dots are located in image space per lens type (x_px, y_px, virtual depth v) by a
   locator (the ETC core in the CLI; any source of :class:`TargetPoints` here).
2. :func:`index_target` merges the up to three per-type detections of a dot, then indexes
   the dots on the grid from the centre outwards by the vectors between neighbours
   (:func:`index_dot_grid`); detections that do not fall on the grid are ignored.
3. The target model is the planar grid ``(a S, b S, 0)`` mm for dot index (a, b) and spacing S.

Then :func:`calibrate_metric` fits the model's T_L, B_0..B_2, x0, y0, k1, k2, d1, d2, dD
(f_L is given) and one 6-DoF pose per image by least squares
(``scipy.optimize.least_squares``, Levenberg-Marquardt or trust-region reflective).

Residual space
--------------
The measurement errors live in image space (x_px, y_px, v), so that is where the residual is
formed: each dot's grid point, moved by its image's pose, is projected into image space
through the model under test (`MetricModel.object_to_image`) and subtracted from the
detection.  Each component is then scaled to object-space millimetres by the local
derivative of the model at the detection (mm per px in x and y, mm of Z per unit of v), and
the depth component is divided by ``w = out_of_plane_downweight`` (default 3; the thesis
used 2-4):

    r = (dX/dx (x - x_model), dY/dy (y - y_model), dZ/dv (v - v_model) / w)   [mm]

so the residuals read like the thesis's object-space distances and ``w`` keeps its meaning.
Two reasons not to do what the thesis did, mapping the detections to object space and
subtracting the posed grid: (1) the noise of v then sits inside the model's nonlinear
argument and biases the fit (errors in variables: 1 % noise in v shrinks the fitted B_i by
about 1 % on the f/2.4 preset); (2) the noise of v, mapped to object space, leaks into X and
Y (the lateral magnification changes with depth) and drowns the precise lateral positions
that fix T_L.  ``FitOptions(residual="object")`` keeps the full local mapping (point (2)
as the thesis; point (1) is avoided either way).  The reported residuals and their 95 %
intervals are the thesis's: detections mapped through the fitted model minus the posed grid.
By default each dot is further weighted by the scatter of its lens type and depth
(``noise_weighting``), and a Cauchy robust loss limits the pull of mislocated dots.

Start values need no hand tuning: the local magnification of the dot grid at each dot,
``M = z'' / Z`` (sensor mm per target mm), gives the image distance ``z'' = f (1 + M)``
(thin lens), and ``z'' = B_L + (v_i - 2) B_i`` is linear in B_L and the B_i, so one linear
least-squares solve over all dots and lens types gives them; the design calculator
(`plen_locate.design.design_for_image_distance`) turns B_L into T_L and the start
`MetricModel`.  Each pose starts from a rigid (Kabsch) fit of the grid to the dots mapped
through that start model.

Coordinates: image space x_px right, y_px down (pixel centres at integers), object space mm
in the camera optical frame (z forward from the main lens, x right, y down), see
`plen_locate.camera`.  Target frame: x along grid index a, y along b, z = 0 on the target.
"""
