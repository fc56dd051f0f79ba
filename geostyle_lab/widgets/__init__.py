"""Notebook helpers: ipywidgets panels, pyvista views, and the CI / full size switch.

The notebooks import this package as ``gw``; its modules, by concern:

- :mod:`~geostyle_lab.widgets.size`: ``GEOSTYLE_NB_SIZE`` and the first cell of every notebook;
- :mod:`~geostyle_lab.widgets.views`: 3D views (VTK window, pyvista backend, :func:`show_mesh`);
- :mod:`~geostyle_lab.widgets.figures`: matplotlib figures and rounded numbers for checked cells;
- :mod:`~geostyle_lab.widgets.panels`: sliders, toggles, progress, :class:`Panel`;
- :mod:`~geostyle_lab.widgets.jacobians` (03), :mod:`~geostyle_lab.widgets.cages` (04),
  :mod:`~geostyle_lab.widgets.symmetry` (05), :mod:`~geostyle_lab.widgets.stylize` (00, 06, 07, 09),
  :mod:`~geostyle_lab.widgets.localized` (08: the part picker, displacement outside the parts),
  :mod:`~geostyle_lab.widgets.gallery` (07: the quality benchmark's stored gallery and numbers),
  :mod:`~geostyle_lab.widgets.comparison` (07: GeoStyle and the baselines, stored and live),
  :mod:`~geostyle_lab.widgets.own_mesh` (09: your own mesh, references, parts, saving the result),
  :mod:`~geostyle_lab.widgets.diffusion` (01, 02): the panels and helpers of those notebooks.

The tutorial notebooks (``notebooks/``) keep their logic here, so that every cell is short and
every widget callback is a package function that a cell can also call in code. A panel runs
headless: set its widgets and call :meth:`Panel.run`::

    panel = stylize_panel(source, guidance, cfg)
    panel.sliders["lambda_sym"].value = 5.0
    result = panel.run()

Environment variables
---------------------
``GEOSTYLE_NB_SIZE`` = ``cpu`` (default) | ``ci`` | ``full``
    Problem sizes of the notebooks (:func:`notebook_size`, :func:`by_size`): ``cpu`` is the real
    method (the ``cpu`` preset) cut to about a minute per run on a 2-core CPU; ``ci`` is the
    miniature CI runs (``make test``, ``make notebooks`` and the browser test set it; the stored
    outputs are its); ``full`` is the whole preset, the paper's on SDXL for a GPU.
``GEOSTYLE_PYVISTA_BACKEND`` = ``canvas`` (default) | ``static`` | ``trame`` | ``server`` | ``client``
    | ``html`` | ``none``
    How :func:`show_mesh` displays 3D views (:func:`select_pyvista_backend`). ``canvas`` is the
    kit's own interactive view (:func:`geostyle_lab.viz.interactive_view_html`): self-contained
    HTML that turns with the mouse in JupyterLab, offline and in a saved notebook, with the static
    picture as its fallback where scripts do not run. ``static`` renders off screen to a PNG only.
    The trame backends need ``pip install "pyvista[jupyter]"`` (a live kernel, or for ``html``
    several MB of vtk.js per view); without trame the canvas view is used, with a warning.
    ``none`` opens native VTK windows (a desktop with a display).
``GEOSTYLE_VTK_WINDOW``
    The VTK render window class (:func:`configure_vtk_window`). By default the kit sets
    ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` before pyvista is imported: EGL (e.g. Mesa's
    ``libegl``) renders off screen without an X server. Where EGL is missing but OSMesa is
    installed (``apt-get install libosmesa6``), set ``GEOSTYLE_VTK_WINDOW=vtkOSOpenGLRenderWindow``.
    An explicit ``VTK_DEFAULT_OPENGL_WINDOW`` is never overridden.

Turntables and before/after pictures use the kit's own differentiable renderer
(:mod:`geostyle_lab.viz`), not OpenGL, so they look the same on every machine.

See notebooks/00_quickstart.ipynb (and every notebook after it).
"""

from geostyle_lab.widgets.cages import CageEditor, box_lines, cage_panel, matrix_to_6d, rotation_y
from geostyle_lab.widgets.comparison import (
    bend_items,
    bend_measures,
    bent_pair,
    comparison_panel,
    comparison_picture,
    comparison_strip,
    comparison_tiles,
    label_image,
    method_run,
    pair_setup,
    result_tile,
    stored_comparison,
)
from geostyle_lab.widgets.diffusion import (
    encoder_sds_steps,
    latent_panel,
    latent_tiles,
    noise_panel,
    quiet_hf_progress,
    sdxl_components,
)
from geostyle_lab.widgets.figures import (
    image_grid_figure,
    metrics_table,
    plot_history,
    plot_schedule,
    reference_tiles,
    rounded,
    turntable_figure,
)
from geostyle_lab.widgets.gallery import RESULTS_DIR, gallery_rows, stored_runs
from geostyle_lab.widgets.jacobians import (
    MATRIX_KEYS,
    JacobianEditor,
    jacobian_panel,
    matrix_from_values,
    matrix_sliders,
)
from geostyle_lab.widgets.localized import (
    DISPLACEMENT_CLIM,
    displacement_items,
    edge_change_by_part,
    localized_runs,
    moved_parts,
    outside_displacement,
    outside_mask,
    part_picker_panel,
    vertex_displacement,
)
from geostyle_lab.widgets.own_mesh import (
    MeshSource,
    TargetMesh,
    load_own_mesh,
    mesh_upload,
    own_references,
    own_setup,
    save_result,
    uploaded_mesh_path,
)
from geostyle_lab.widgets.panels import Panel, Progress, png_bytes, slider, toggle
from geostyle_lab.widgets.size import DEFAULT_SIZE, ENV_SIZE, SIZES, by_size, notebook_size, setup_notebook
from geostyle_lab.widgets.stylize import (
    ABLATION_KEYS,
    ABLATION_LABELS,
    ABLATIONS,
    LAMBDAS,
    DemoSetup,
    RunOutput,
    ablation_panel,
    ablation_table,
    cage_picture,
    config_from_values,
    demo_setup,
    notebook_config,
    run_ablations,
    run_stylizer,
    stylize_panel,
    target_measures,
)
from geostyle_lab.widgets.symmetry import (
    ASYMMETRY_CLIM,
    SYMMETRY_RUNS,
    asymmetric_bump,
    asymmetry_items,
    lengthen_part,
    mirror_asymmetry,
    one_sided_setup,
    pair_asymmetry,
    planes_found,
    source_pairs,
    symmetrize,
    symmetry_panel,
    symmetry_run_panel,
    symmetry_runs,
    vertex_asymmetry,
)
from geostyle_lab.widgets.views import (
    DEFAULT_VTK_WINDOW,
    ENV_BACKEND,
    ENV_VTK_WINDOW,
    PYVISTA_BACKENDS,
    TRAME_BACKENDS,
    VTK_WINDOWS,
    MeshItem,
    configure_vtk_window,
    import_pyvista,
    mesh_plotter,
    select_pyvista_backend,
    show_mesh,
    to_polydata,
    trame_available,
)

__all__ = [
    "comparison_strip",
    "bend_items",
    "bend_measures",
    "bent_pair",
    "pair_setup",
    "comparison_panel",
    "comparison_picture",
    "comparison_tiles",
    "label_image",
    "method_run",
    "result_tile",
    "stored_comparison",
    "DISPLACEMENT_CLIM",
    "displacement_items",
    "localized_runs",
    "outside_displacement",
    "outside_mask",
    "vertex_displacement",
    "ASYMMETRY_CLIM",
    "SYMMETRY_RUNS",
    "asymmetry_items",
    "lengthen_part",
    "mirror_asymmetry",
    "one_sided_setup",
    "pair_asymmetry",
    "source_pairs",
    "symmetry_run_panel",
    "symmetry_runs",
    "vertex_asymmetry",
    "uploaded_mesh_path",
    "save_result",
    "own_setup",
    "own_references",
    "mesh_upload",
    "load_own_mesh",
    "TargetMesh",
    "MeshSource",
    "ABLATION_KEYS",
    "ABLATION_LABELS",
    "ablation_panel",
    "ablation_table",
    "ABLATIONS",
    "asymmetric_bump",
    "box_lines",
    "by_size",
    "cage_panel",
    "cage_picture",
    "CageEditor",
    "config_from_values",
    "configure_vtk_window",
    "DEFAULT_VTK_WINDOW",
    "DEFAULT_SIZE",
    "demo_setup",
    "DemoSetup",
    "edge_change_by_part",
    "encoder_sds_steps",
    "ENV_BACKEND",
    "ENV_SIZE",
    "ENV_VTK_WINDOW",
    "gallery_rows",
    "image_grid_figure",
    "import_pyvista",
    "jacobian_panel",
    "JacobianEditor",
    "LAMBDAS",
    "latent_panel",
    "latent_tiles",
    "matrix_from_values",
    "MATRIX_KEYS",
    "matrix_sliders",
    "matrix_to_6d",
    "mesh_plotter",
    "MeshItem",
    "metrics_table",
    "moved_parts",
    "noise_panel",
    "notebook_config",
    "notebook_size",
    "Panel",
    "part_picker_panel",
    "planes_found",
    "plot_history",
    "plot_schedule",
    "png_bytes",
    "Progress",
    "PYVISTA_BACKENDS",
    "quiet_hf_progress",
    "reference_tiles",
    "RESULTS_DIR",
    "rotation_y",
    "rounded",
    "run_ablations",
    "run_stylizer",
    "RunOutput",
    "sdxl_components",
    "select_pyvista_backend",
    "setup_notebook",
    "show_mesh",
    "SIZES",
    "slider",
    "stored_runs",
    "stylize_panel",
    "target_measures",
    "symmetrize",
    "symmetry_panel",
    "to_polydata",
    "toggle",
    "trame_available",
    "TRAME_BACKENDS",
    "turntable_figure",
    "VTK_WINDOWS",
]
