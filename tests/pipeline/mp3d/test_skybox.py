"""Reading skyboxes from the Matterport3D download: combined, six faces, or straight from the zip."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from conftest import write_skyboxes
from PIL import Image

from pipeline.common.errors import InputError
from pipeline.mp3d.skybox import halve, load_skybox, skybox_sha256


def _decoded_faces(scans, scan, vp):
    folder = scans / scan / "matterport_skybox_images"
    return np.concatenate(
        [np.asarray(Image.open(folder / f"{vp}_skybox{k}_sami.jpg").convert("RGB")) for k in range(6)], 1
    )


def test_six_faces_and_the_zip_give_the_same_skybox(tmp_path):
    write_skyboxes(tmp_path / "a", "s", ["v"], face=16, layout="sami")
    write_skyboxes(tmp_path / "b", "s", ["v"], face=16, layout="zip")
    faces = load_skybox(tmp_path / "a", "s", "v")
    assert faces.shape == (16, 96, 3)
    assert np.array_equal(faces, _decoded_faces(tmp_path / "a", "s", "v"))
    assert np.array_equal(load_skybox(tmp_path / "b", "s", "v"), faces)
    sha = skybox_sha256(tmp_path / "b", "s", "v")
    assert len(sha) == 6 and all(k.startswith("s/matterport_skybox_images.zip:s/") for k in sha)


def test_combined_file_is_preferred_and_read_as_is(tmp_path):
    folder = write_skyboxes(tmp_path, "s", ["v"], face=8, layout="sami")
    img = np.arange(8 * 48 * 3, dtype=np.uint8).reshape(8, 48, 3)
    Image.fromarray(img).save(folder / "v_skybox_small.png", format="PNG")
    (folder / "v_skybox_small.png").rename(folder / "v_skybox_small.jpg")  # lossless bytes under the jpg name
    assert np.array_equal(load_skybox(tmp_path, "s", "v"), img)
    assert list(skybox_sha256(tmp_path, "s", "v")) == ["s/matterport_skybox_images/v_skybox_small.jpg"]


def test_halve_is_opencv_area_at_factor_two():
    face = np.array([[[0], [1]], [[1], [1]]], np.uint8).repeat(3, 2)  # sum 3: (3 + 2) >> 2 = 1
    assert halve(face).tolist() == [[[1, 1, 1]]]
    face = np.array([[[255], [254]], [[0], [0]]], np.uint8).repeat(3, 2)  # 509 + 2 >> 2 = 127
    assert halve(face).tolist() == [[[127, 127, 127]]]


def test_full_resolution_faces_are_halved_to_mattersims_512(tmp_path):
    folder = tmp_path / "s" / "matterport_skybox_images"
    folder.mkdir(parents=True)
    img = np.zeros((1024, 1024, 3), np.uint8)
    img[:, 512:] = 200
    for k in range(6):
        Image.fromarray(img).save(folder / f"v_skybox{k}_sami.png", format="PNG")
        (folder / f"v_skybox{k}_sami.png").rename(folder / f"v_skybox{k}_sami.jpg")
    sky = load_skybox(tmp_path, "s", "v")
    assert sky.shape == (512, 3072, 3) and sky[0, 255, 0] == 0 and sky[0, 256, 0] == 200


def _message(fn) -> str:
    with pytest.raises(InputError) as e:
        fn()
    return str(e.value)


def test_bad_skyboxes_name_the_file(tmp_path):
    folder = write_skyboxes(tmp_path, "s", ["v", "w"], face=8)
    data = (folder / "v_skybox_small.jpg").read_bytes()
    (folder / "v_skybox_small.jpg").write_bytes(data[: len(data) // 2])
    assert "v_skybox_small.jpg" in _message(lambda: load_skybox(tmp_path, "s", "v"))
    Image.fromarray(np.zeros((8, 40, 3), np.uint8)).save(folder / "w_skybox_small.jpg")
    assert "40x8, expected six square faces" in _message(lambda: load_skybox(tmp_path, "s", "w"))
    assert "no skybox of viewpoint u" in _message(lambda: load_skybox(tmp_path, "s", "u"))
    (tmp_path / "t").mkdir()
    assert "holds neither matterport_skybox_images/" in _message(lambda: load_skybox(tmp_path, "t", "v"))


def test_zip_without_the_viewpoint_and_faces_of_two_sizes(tmp_path):
    write_skyboxes(tmp_path, "s", ["v"], face=8, layout="zip")
    assert "matterport_skybox_images.zip: no skybox of viewpoint w" in _message(lambda: load_skybox(tmp_path, "s", "w"))
    with zipfile.ZipFile(tmp_path / "s" / "matterport_skybox_images.zip", "a") as zf:
        for k in range(6):
            buf = io.BytesIO()
            Image.fromarray(np.zeros((8, 8 if k else 16, 3), np.uint8)).save(buf, format="JPEG")
            zf.writestr(f"s/matterport_skybox_images/x_skybox{k}_sami.jpg", buf.getvalue())
    assert "x_skybox0_sami.jpg: skybox face is 16x8, expected square" in _message(
        lambda: load_skybox(tmp_path, "s", "x")
    )
