"""Edge cases of a stylization run and of the commands around it: localized edits that keep
the other parts exactly in place and take the --parts file's own ids, runs whose every step was
skipped, and the command-line edge cases (bounds, progress bars, one-line warnings, samples
in info/eval, welded Euler characteristic, PIL references)."""

from __future__ import annotations

import contextlib
import io
import json
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from geostyle_lab.cli import main
from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import GeoStyleError, PartsError
from geostyle_lab.geometry.deform import JacobianField
from geostyle_lab.geometry.io import load_mesh, save_mesh
from geostyle_lab.geometry.mesh import Mesh, mesh_stats
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.base import Guidance
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.run.stylize import stylize
from geostyle_lab.run.stylizer import Stylizer

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SMALL = ["--set", "resolution=32", "--set", "reference_resolution=16", "--set", "views_per_iter=1",
         "--set", "aux_samples=16", "--set", "turntable_frames=2", "--no-progress"]


def one_error_line(err: str, command: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"geostyle {command}: error: ") and "Traceback" not in err, err
    return lines[0]


def seamed_sphere(n_lat: int = 10, n_lon: int = 16) -> Mesh:
    """A latitude-longitude sphere (about ``(n_lat + 1)(n_lon + 1)`` vertices) with a UV seam: the last column
    and the pole rows are exact copies of positions (welded by JacobianField), with UVs."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)
    phi = np.linspace(0.0, 2.0 * np.pi, n_lon + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1)
    v[:, -1] = v[:, 0]  # the seam: bit-identical duplicates
    v[0, :], v[-1, :] = v[0, 0], v[-1, 0]  # the poles
    idx = np.arange(v.shape[0] * v.shape[1]).reshape(v.shape[:2])
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            if i > 0:
                faces.append((a, b, d))
            if i < n_lat - 1:
                faces.append((b, c, d))
    uv = np.stack([p / (2 * np.pi), 1.0 - t / np.pi], -1).reshape(-1, 2)
    used, faces = np.unique(np.asarray(faces, np.int64), return_inverse=True)  # drop unused pole copies
    faces = faces.reshape(-1, 3)
    verts = v.reshape(-1, 3)[used] * [1.0, 0.7, 0.9]
    return Mesh(vertices=verts, faces=faces, uvs=uv[used], face_uvs=faces.copy())


def upper_part(mesh: Mesh, low: int = 0, high: int = 1) -> np.ndarray:
    centres = mesh.vertices[mesh.faces].mean(axis=1)
    return np.where(centres[:, 1] > 0.2, high, low).astype(np.int64)


@pytest.fixture(scope="module")
def style_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rel_style") / "giraffe"
    render_references(load_sample("quadruped_giraffe").mesh, n_views=4, out_dir=out, resolution=32)
    return out


@pytest.fixture(scope="module")
def cfg(style_dir):
    return StylizeConfig().override({
        "iters": 4, "coarse_iters": 2, "resolution": 32, "reference_resolution": 16, "views_per_iter": 1,
        "aux_samples": 16, "style": str(style_dir), "checkpoint_every": 0, "preview_every": 0,
        "turntable_frames": 2, "lr_jacobians": 0.05,
    })


@pytest.fixture(scope="module")
def guidance(cfg):
    return build_guidance(**guidance_inputs(cfg))


# --- localized edits ---------------------------------------------------------------------------------
def random_jacobians(field: JacobianField, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        field.jacobians.add_(0.3 * torch.randn(field.jacobians.shape, generator=g))


@pytest.mark.parametrize("which", ["table", "seamed_sphere"])
def test_unselected_vertices_stay_bitwise_in_place(which):
    if which == "table":
        sample = load_sample("table")
        mesh, labels = sample.mesh, sample.face_labels
        selected = labels == 0  # the top moves, the legs must not
    else:
        mesh = seamed_sphere()
        labels = upper_part(mesh)
        selected = labels == 1
    field = JacobianField(mesh, face_mask=torch.as_tensor(selected))
    random_jacobians(field)
    v = field.vertices().detach()
    source = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    frozen = np.zeros(mesh.num_vertices, dtype=bool)
    frozen[mesh.faces[~selected].reshape(-1)] = True
    assert torch.equal(v[frozen], source[frozen])  # bitwise, seam duplicates included
    moved = np.zeros(mesh.num_vertices, dtype=bool)
    moved[mesh.faces[selected].reshape(-1)] = True
    moved &= ~frozen
    assert (v[moved] - source[moved]).abs().max() > 1e-2  # the selected part does deform
    # the seam stays closed
    w = mesh.vertices
    dup = [(i, j) for i in range(len(w)) for j in range(i + 1, min(i + 40, len(w))) if np.all(w[i] == w[j])]
    for i, j in dup:
        assert torch.equal(v[i], v[j])


def test_unselected_part_is_unmoved_by_a_stylize_run(cfg, guidance):
    mesh = seamed_sphere()
    labels = upper_part(mesh)
    run_cfg = cfg.override({"local_parts": [1], "symmetry": "off"})
    untouched = Stylizer(run_cfg, mesh, guidance, face_labels=labels).result_vertices()
    result = stylize(run_cfg, mesh, guidance=guidance, face_labels=labels, progress=False)
    frozen = np.zeros(mesh.num_vertices, dtype=bool)
    frozen[mesh.faces[labels == 0].reshape(-1)] = True
    np.testing.assert_array_equal(result.mesh.vertices[frozen], untouched[frozen])
    assert np.abs(result.mesh.vertices[~frozen] - untouched[~frozen]).max() > 0


def test_local_parts_use_the_ids_of_the_parts_file(cfg, guidance, tmp_path):
    mesh = seamed_sphere()
    labels = upper_part(mesh, low=5, high=7)
    path = tmp_path / "labels.npy"
    np.save(path, labels)
    st = Stylizer(cfg.override({"parts": str(path), "local_parts": [7], "symmetry": "off"}), mesh, guidance)
    assert torch.equal(st.field.face_mask, torch.as_tensor(labels == 7))
    with pytest.raises(PartsError, match=r"^local_parts \[1\] not among the mesh's parts \[5, 7\]$"):
        Stylizer(cfg.override({"parts": str(path), "local_parts": [1], "symmetry": "off"}), mesh, guidance)


@pytest.mark.parametrize("preset_name", ["cpu", "paper"])
def test_local_parts_keep_every_unselected_vertex_bitwise_in_every_preset(preset_name, style_dir):
    from geostyle_lab.config import preset

    sphere = seamed_sphere()
    labels = upper_part(sphere)
    # float64, off-centre: the round trip through the normalized frame would round it
    mesh = sphere.with_vertices(sphere.vertices * 3.7 + [0.3, 1e3, -2.0])
    run_cfg = preset(preset_name).override({
        "iters": 3, "coarse_iters": 2, "resolution": 32, "reference_resolution": 16, "views_per_iter": 1,
        "aux_views_per_iter": 1, "aux_samples": 16, "style": str(style_dir), "checkpoint_every": 0,
        "turntable_frames": 2, "lr_jacobians": 0.05, "lr_cage": 0.05, "local_parts": [1], "symmetry": "off",
        "symmetry_reference_iou": None, "view_sampling": "random",
    })
    result = stylize(run_cfg, mesh, face_labels=labels, progress=False)
    frozen = np.zeros(mesh.num_vertices, dtype=bool)
    frozen[mesh.faces[labels == 0].reshape(-1)] = True
    assert 0 < frozen.sum() < mesh.num_vertices
    np.testing.assert_array_equal(result.mesh.vertices[frozen], mesh.vertices[frozen])  # bit for bit
    assert np.abs(result.mesh.vertices[~frozen] - mesh.vertices[~frozen]).max() > 0  # the selection moved


def test_unreferenced_vertices_stay_where_they_are(cfg, guidance):
    sphere = seamed_sphere()
    extra = np.array([[5.0, 5.0, 5.0], [6.0, -6.0, 6.0]])
    mesh = Mesh(vertices=np.vstack([extra[:1], sphere.vertices, extra[1:]]), faces=sphere.faces + 1)
    result = stylize(cfg, mesh, progress=False, guidance=guidance)
    v = result.mesh.vertices
    assert v.shape == mesh.vertices.shape and np.isfinite(v).all()
    np.testing.assert_array_equal(v[[0, -1]], extra)  # used by no face: not moved
    alone = stylize(cfg, sphere, progress=False, guidance=guidance).mesh.vertices
    np.testing.assert_array_equal(v[1:-1], alone)  # the rest as if they were not there


# --- every step skipped ---------------------------------------------------------------------------------
class NaNGuidance(Guidance):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, images, views=None, generator=None):
        out = dict(self.inner(images, views, generator=generator))
        out["sds"] = out["sds"] * float("nan")
        return out


def test_a_run_whose_every_step_was_skipped_fails(cfg, guidance, tmp_path):
    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(GeoStyleError, match="every one of the 4 iterations had a non-finite"):
            stylize(cfg, seamed_sphere(), guidance=NaNGuidance(guidance), out_dir=out, progress=False)
    assert not out.exists()  # the folder it created is gone, nothing of value was in it


def test_skipped_cage_steps_alone_are_not_a_failed_run(cfg, guidance, tmp_path):
    out = tmp_path / "run"
    coarse_only = cfg.override({"iters": 3, "coarse_iters": 3, "lambda_aux_sds": 1e308})  # cage loss inf
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = stylize(coarse_only, seamed_sphere(), guidance=guidance, out_dir=out, progress=False)
    assert all("cage step" in str(w.message) for w in caught if "skipped" in str(w.message))
    assert result.metrics["skipped_steps"] == 3 and result.metrics["iterations"] == 3
    assert (out / "stylized.obj").is_file()


def test_cli_all_steps_skipped_exits_2_with_one_line(style_dir, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(out),
                 "--iters", "2", "--set", "lambda_sds=1e39", *SMALL])
    captured = capsys.readouterr()
    assert code == 2 and "done" not in captured.out
    assert "non-finite" in one_error_line(captured.err, "stylize")


# --- smaller fixes -------------------------------------------------------------------------------------
def test_failed_stylize_leaves_no_empty_folder(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["stylize", "--mesh", "sample:table", "--style", str(tmp_path / "nowhere"), "--out", str(out),
                 *SMALL])
    assert code == 2 and "nowhere" in one_error_line(capsys.readouterr().err, "stylize")
    assert not out.exists()


def test_references_out_existing_file(tmp_path, capsys):
    target = tmp_path / "file.txt"
    target.write_text("mine")
    assert main(["references", "sample:table", "--out", str(target), "--views", "1", "--res", "16"]) == 2
    assert "exists and is not a folder" in one_error_line(capsys.readouterr().err, "references")
    assert target.read_text() == "mine"


@pytest.mark.parametrize("command", ["render", "references"])
def test_views_are_bounded_and_progress_is_shown(command, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([command, "sample:table", "--out", str(out), "--views", "5000", "--res", "8"]) == 2
    assert "--views must lie in [1, 1000]" in one_error_line(capsys.readouterr().err, command)
    assert not out.exists()
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([command, "sample:table", "--out", str(out), "--views", "2", "--res", "16"]) == 0
    err = capsys.readouterr().err
    assert f"{command}:" in err and "2/2" in err  # the tqdm bar


def test_render_fps_zero_is_refused_before_writing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["render", "sample:table", "--out", str(out), "--views", "2", "--res", "16", "--fps", "0",
                 "--no-progress"]) == 2
    assert "--fps" in one_error_line(capsys.readouterr().err, "render")
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a CPU-only torch")
def test_stylize_on_missing_cuda_is_one_line(style_dir, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(out),
                 "--device", "cuda", *SMALL])
    assert code == 2 and "cuda" in one_error_line(capsys.readouterr().err, "stylize")
    assert not out.exists()


def test_binary_manifest_is_one_line(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_bytes(b"\xff\xfe\x00\x81" * 50)
    assert main(["batch", str(path), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    assert "not a text" in one_error_line(capsys.readouterr().err, "batch")


def test_info_and_eval_take_samples(capsys):
    assert main(["info", "sample:table", "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["faces"] == load_sample("table").mesh.num_faces
    assert main(["eval", "--source", "sample:table", "--result", "sample:table", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["chamfer_to_source"] == 0.0 and metrics["euler_source"] == stats["euler_characteristic"]


def test_warnings_print_as_one_line():
    from geostyle_lab.cli import _one_line_warnings
    from geostyle_lab.geometry.mesh import GeoStyleWarning

    saved = warnings.formatwarning
    try:
        _one_line_warnings("render")
        text = warnings.formatwarning("m.obj: 3 boundary edges\n(open mesh)", GeoStyleWarning,
                                      "/src/mesh.py", 547, "    warnings.warn(")
    finally:
        warnings.formatwarning = saved
    assert text == "geostyle render: warning: m.obj: 3 boundary edges (open mesh)\n"


def test_metrics_euler_counts_the_welded_mesh(tmp_path):
    from geostyle_lab.metrics import evaluate

    mesh = load_mesh("geostyle_lab/data/meshes/uv_cube.obj")
    m = evaluate(mesh.vertices, mesh.faces, mesh.vertices, mesh.faces)
    assert m["euler_source"] == m["euler_result"] == mesh_stats(mesh)["euler_characteristic"] == 2
    sphere = seamed_sphere()
    save_mesh(tmp_path / "s.obj", sphere)
    assert evaluate(sphere.vertices, sphere.faces, sphere.vertices, sphere.faces)["euler_source"] == 2


def test_reference_guidance_takes_pil_images():
    from geostyle_lab.guidance.reference import ReferenceGuidance
    from geostyle_lab.guidance.references_io import load_references

    refs = render_references(load_sample("table").mesh, n_views=2, resolution=16)
    pil = [Image.fromarray((im.permute(1, 2, 0).numpy() * 255).astype(np.uint8), "RGBA")
           for im in refs.images]
    loaded = load_references(pil)
    assert loaded.images.shape == (2, 4, 16, 16)
    assert load_references(pil[0]).images.shape == (1, 4, 16, 16)
    guidance = ReferenceGuidance(pil, resolution=8, augment=False)
    out = guidance(torch.rand(1, 3, 16, 16, requires_grad=True), generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out["sds"])


def test_a_users_file_beside_the_outputs_is_never_replaced(cfg, guidance, tmp_path):
    src = load_mesh("geostyle_lab/data/meshes/uv_cube.obj")
    out = tmp_path / "run"
    out.mkdir()
    (out / src.mtllib).write_text("# the user's own material library\n")
    stylize(cfg, src, guidance=guidance, out_dir=out, overwrite=True, progress=False)
    assert (out / src.mtllib).read_text() == "# the user's own material library\n"
    assert (out / "stylized.obj").is_file() and not (out / ".staging").exists()


# --- one config path for stylize and batch ------------------------------------------------------------
def stylize_args(*words):
    from geostyle_lab.cli import build_parser

    return build_parser().parse_args(["stylize", "--mesh", "sample:table", "--out", "o", *words])


@pytest.mark.parametrize("preset_name", ["paper", "official", "demo", "cpu"])
@pytest.mark.parametrize("iters", [20, 5000])
def test_batch_and_stylize_make_the_same_run_of_the_same_settings(preset_name, iters, style_dir):
    from geostyle_lab.batch import expand_manifest
    from geostyle_lab.commands.stylize import build_config
    from geostyle_lab.run.checkpoints import run_identity

    manifest = expand_manifest({"base": {"preset": preset_name, "style": str(style_dir),
                                         "overrides": {"iters": iters, "seed": 3}},
                                "jobs": [{"mesh": "sample:table"}]})
    job = manifest.jobs[0].config
    cli = build_config(stylize_args("--preset", preset_name, "--style", str(style_dir), "--iters", str(iters),
                                    "--seed", "3"))
    assert job.to_dict() == cli.to_dict()
    mesh = load_sample("table").mesh
    assert run_identity(job, mesh) == run_identity(cli, mesh)  # one schedule, one trajectory


def test_preset_and_config_combine_preset_first(tmp_path):
    from geostyle_lab.batch import expand_manifest
    from geostyle_lab.commands.stylize import build_config
    from geostyle_lab.config import preset

    empty, some, other = tmp_path / "empty.yaml", tmp_path / "some.yaml", tmp_path / "other.yaml"
    empty.write_text("")
    some.write_text("weights: {lambda_sym: 3}\n")
    other.write_text("preset: paper\nlambda_sym: 3\n")
    cpu = build_config(stylize_args("--preset", "cpu"))
    assert build_config(stylize_args("--preset", "cpu", "--config", str(empty))).to_dict() == cpu.to_dict()
    combined = build_config(stylize_args("--preset", "cpu", "--config", str(some)))
    assert combined.to_dict() == cpu.override({"lambda_sym": 3}).to_dict()
    assert combined.cages.aux_render == preset("cpu").cages.aux_render == "glued"
    with pytest.raises(GeoStyleError, match=r"other\.yaml: preset: 'paper' conflicts with the preset 'cpu'"):
        build_config(stylize_args("--preset", "cpu", "--config", str(other)))
    # the same in a batch manifest's base
    job = expand_manifest({"base": {"preset": "cpu", "config": str(some), "style": "s"},
                           "jobs": [{"mesh": "sample:table"}]}).jobs[0].config
    assert job.cages.aux_render == "glued" and job.weights.lambda_sym == 3


# --- references that would be silently wrong ---------------------------------------------------------------
def test_a_16_bit_grayscale_reference_keeps_its_shading(tmp_path):
    from geostyle_lab.guidance.references_io import load_references

    refs = render_references(load_sample("table").mesh, n_views=1, resolution=32)
    rgba = refs.images[0]
    gray8 = (rgba[:3].mean(0) * rgba[3] + (1 - rgba[3])).numpy()  # on white
    (tmp_path / "g8").mkdir()
    (tmp_path / "g16").mkdir()
    Image.fromarray((gray8 * 255 + 0.5).astype(np.uint8), "L").save(tmp_path / "g8" / "a.png")
    Image.fromarray((gray8 * 65535 + 0.5).astype(np.uint16)).save(tmp_path / "g16" / "a.png")
    assert Image.open(tmp_path / "g16" / "a.png").mode.startswith("I")
    eight, sixteen = load_references(tmp_path / "g8"), load_references(tmp_path / "g16")
    inside = eight.images[0, 3] > 0.5
    assert inside.any() and torch.equal(inside, sixteen.images[0, 3] > 0.5)
    diff = (eight.images[0, :3] - sixteen.images[0, :3]).abs()[:, inside]
    assert float(diff.max()) <= 1.5 / 255  # the same picture, not a flat white silhouette
    assert float(sixteen.images[0, :3, inside].std()) > 0.02


@pytest.mark.parametrize("kind", ["1x1", "white", "transparent"])
def test_an_empty_reference_is_refused_naming_the_file(kind, style_dir, tmp_path, capsys):
    folder = tmp_path / "empty_style"
    folder.mkdir()
    image = {"1x1": Image.new("RGB", (1, 1), (40, 40, 40)),
             "white": Image.new("RGB", (64, 64), (255, 255, 255)),
             "transparent": Image.new("RGBA", (64, 64), (200, 10, 10, 0))}[kind]
    image.save(folder / "a.png")
    out = tmp_path / "run"
    code = main(["stylize", "--mesh", "sample:table", "--style", str(folder), "--out", str(out),
                 "--iters", "2", *SMALL])
    line = one_error_line(capsys.readouterr().err, "stylize")
    assert code == 2 and "a.png: the reference shows no shape" in line
    assert not out.exists()


def test_an_image_over_the_pixel_limit_is_one_line(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "big"
    folder.mkdir()
    Image.new("1", (400, 400)).save(folder / "big.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 400 * 400 // 4)  # as a 14000² picture is to the default
    code = main(["stylize", "--mesh", "sample:table", "--style", str(folder), "--out", str(tmp_path / "o"),
                 "--iters", "2", *SMALL])
    line = one_error_line(capsys.readouterr().err, "stylize")
    assert code == 2 and "big.png: image too large" in line


# --- inputs that gave tracebacks --------------------------------------------------------------------------
def test_a_single_triangle_renders_and_stylizes(style_dir, tmp_path, capsys):
    tri = tmp_path / "tri.obj"
    tri.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["render", str(tri), "--out", str(tmp_path / "r"), "--views", "2", "--res", "16",
                     "--no-progress"]) == 0
        assert main(["stylize", "--mesh", str(tri), "--style", str(style_dir), "--out", str(tmp_path / "s"),
                     "--iters", "2", *SMALL]) == 0
    assert "Traceback" not in capsys.readouterr().err
    out = load_mesh(tmp_path / "s" / "stylized.obj")
    assert out.num_faces == 1 and np.isfinite(out.vertices).all()


def test_an_exploding_learning_rate_is_one_line(style_dir, tmp_path, capsys):
    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(out),
                     "--iters", "3", "--set", "lr_jacobians=1e308", *SMALL])
    line = one_error_line(capsys.readouterr().err, "stylize")
    assert code == 2 and "diverged" in line and "lr_jacobians" in line
    assert not out.exists()


@pytest.mark.parametrize("kind", ["deep", "aliases", "duplicate", "flat_and_section"])
def test_hostile_yaml_configs_are_one_line(kind, style_dir, tmp_path, capsys):
    path = tmp_path / f"{kind}.yaml"
    path.write_text({
        "deep": "run: {extra: {a: " + "[" * 5000 + "]" * 5000 + "}}\n",
        "aliases": "run:\n  extra:\n    a: &a [x, x, x, x, x, x, x, x, x, x]\n"
                   "    b: &b [*a, *a, *a, *a, *a]\n    c: [*b, *b, *b, *b, *b]\n",
        "duplicate": "weights:\n  lambda_sym: 3\n  lambda_sym: 5\n",
        "flat_and_section": "lambda_sym: 3\nweights: {lambda_sym: 5}\n",
    }[kind])
    expected = {"deep": "nested more than", "aliases": "aliases", "duplicate": "'lambda_sym' is given twice",
                "flat_and_section": "weights.lambda_sym is given twice"}[kind]
    out = tmp_path / "run"
    code = main(["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(out),
                 "--config", str(path), *SMALL])
    line = one_error_line(capsys.readouterr().err, "stylize")
    assert code == 2 and f"{kind}.yaml" in line and expected in line, line
    assert not out.exists()


def test_an_empty_section_in_a_config_is_no_section(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("cages:\nweights: {lambda_sym: 3}\n")
    assert StylizeConfig.from_yaml(path) == StylizeConfig().override({"lambda_sym": 3})


# --- minor items ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [["--set", "iters=abc"], ["--ref-views", "0"], ["--source", "nosuch"]])
def test_a_failed_demo_start_leaves_no_folder(bad, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--no-progress", *bad]) == 2
    one_error_line(capsys.readouterr().err, "demo")
    assert not out.exists()


def test_temporary_files_of_a_killed_write_are_removed_by_the_next_run(cfg, guidance, tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    stale = [out / "checkpoints" / ".ckpt_000002.pt.tmp99999", out / ".config.yaml.tmp12345"]
    for path in stale:
        path.write_bytes(b"half a file")
    (out / "checkpoints" / "notes.tmp1").write_text("not ours")  # no leading dot: not a temporary of ours
    stylize(cfg, seamed_sphere(), guidance=guidance, out_dir=out, resume=True, progress=False)
    assert not any(path.exists() for path in stale)
    assert (out / "checkpoints" / "notes.tmp1").read_text() == "not ours"


def test_a_failed_atomic_write_names_the_file_not_its_temporary(tmp_path, monkeypatch):
    import errno as errno_module

    from geostyle_lab.errors import OutputError
    from geostyle_lab.run.outputs import atomic_write_bytes

    real_open = open

    def full_open(path, *args, **kwargs):
        if ".tmp" in str(path):
            raise OSError(errno_module.ENOSPC, "No space left on device", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", full_open)
    with pytest.raises(OutputError) as caught:
        atomic_write_bytes(tmp_path / "config.yaml", b"x")
    assert str(caught.value).startswith(f"{tmp_path / 'config.yaml'}: cannot write (disk full")
    assert ".tmp" not in str(caught.value)


@pytest.mark.parametrize("entry, expected", [
    ({"distance": 0}, "distance must be positive"),
    ({"fov": 200}, "fov must lie in (0, 180)"),
    ({"elevation": 95}, "elevation must lie in [-90, 90]"),
    ({"file": "../outside.png"}, "names a file outside the style folder"),
])
def test_views_json_entries_are_checked_naming_the_file(entry, expected, tmp_path):
    from geostyle_lab.guidance.references_io import load_references

    refs = render_references(load_sample("table").mesh, n_views=2, resolution=16, out_dir=tmp_path / "style")
    assert len(refs) == 2
    Image.open(tmp_path / "style" / "view_000.png").save(tmp_path / "outside.png")
    views = json.loads((tmp_path / "style" / "views.json").read_text())
    views["views"][1].update(entry)
    if "file" in entry:
        (tmp_path / "style" / "view_001.png").unlink()
    (tmp_path / "style" / "views.json").write_text(json.dumps(views))
    with pytest.raises(GeoStyleError) as caught:
        load_references(tmp_path / "style")
    assert "views.json: entry 1" in str(caught.value) and expected in str(caught.value)


def test_another_meshs_checkpoint_past_iters_is_another_run(cfg, guidance, tmp_path):
    out = tmp_path / "run"
    stylize(cfg, seamed_sphere(), guidance=guidance, out_dir=out, progress=False)
    other = seamed_sphere(8, 12)
    with pytest.raises(GeoStyleError, match="belongs to another run") as caught:
        stylize(cfg.override({"iters": 2}), other, guidance=guidance, out_dir=out, resume=True,
                progress=False)
    assert "--iters" not in str(caught.value).split(";")[0]


def test_config_that_is_a_folder_or_dev_null(tmp_path):
    with pytest.raises(GeoStyleError, match="is a folder, not a config file"):
        StylizeConfig.from_yaml(tmp_path)
    assert StylizeConfig.from_yaml("/dev/null") == StylizeConfig()


def test_batch_dry_run_checks_that_the_meshes_exist(style_dir, tmp_path, capsys):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"base: {{style: {style_dir}}}\n"
                        "jobs:\n  - {mesh: sample:table}\n  - {mesh: nowhere.obj}\n")
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["batch", str(manifest), "--out", str(tmp_path / "b"), "--dry-run"]) == 0
    missing = [str(w.message) for w in caught if "does not exist" in str(w.message)]
    assert len(missing) == 1 and "nowhere.obj does not exist" in missing[0]
