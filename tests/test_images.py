"""Finding and reading images: listing, channel/bit-depth handling, bad files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import make_texture, write_bad_images, write_image
from PIL import Image

from giftcli.io import images
from giftcli.io.images import ImageError, list_images, read_image, resize_max


def test_list_images_recursive_case_insensitive(tmp_path):
    rgb = make_texture(16, 16)
    for name in ("b.JPG", "a.png", "sub/c.Jpeg", "sub/deeper/d.TIFF", "sub/e.webp", "f.ppm"):
        write_image(tmp_path / name, rgb)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "feats.h5").write_bytes(b"")
    (tmp_path / "folder.jpg").mkdir()  # a directory with an image suffix is not an image
    assert list_images(tmp_path) == [
        "a.png",
        "b.JPG",
        "f.ppm",
        "sub/c.Jpeg",
        "sub/deeper/d.TIFF",
        "sub/e.webp",
    ]


def test_list_images_from_list(tmp_path):
    write_image(tmp_path / "x/1.png", make_texture(16, 16))
    write_image(tmp_path / "2.png", make_texture(16, 16))
    listing = tmp_path / "list.txt"
    listing.write_text("# chosen images\nx/1.png\n\n  2.png  \n")
    assert list_images(tmp_path, listing) == ["x/1.png", "2.png"]
    listing.write_text("2.png\nmissing.png\n")
    with pytest.raises(ImageError, match=r"list.txt: 1 listed image\(s\) not under .*missing.png"):
        list_images(tmp_path, listing)


def test_list_images_not_a_directory(tmp_path):
    with pytest.raises(ImageError, match="not a directory"):
        list_images(tmp_path / "nowhere")
    assert list_images(tmp_path) == []


def test_read_color_png_is_rgb(tmp_path):
    rgb = make_texture(24, 32)
    out = read_image(write_image(tmp_path / "c.png", rgb))
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, rgb)


def test_read_gray_alpha_and_16_bit(tmp_path):
    rgb = make_texture(24, 32)
    gray = rgb[:, :, 0]
    cv2.imwrite(str(tmp_path / "gray.pgm"), gray)
    Image.fromarray(np.dstack([gray, np.full_like(gray, 9)]), "LA").save(tmp_path / "la.png")
    rgba = np.dstack([rgb, np.full_like(gray, 9)])
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    cv2.imwrite(str(tmp_path / "gray16.png"), gray.astype(np.uint16) * 257)
    cv2.imwrite(
        str(tmp_path / "rgb16.tif"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257
    )
    gray3 = np.repeat(gray[:, :, None], 3, axis=2)
    for name, expected in [
        ("gray.pgm", gray3),
        ("la.png", gray3),
        ("rgba.png", rgb),
        ("gray16.png", gray3),
        ("rgb16.tif", rgb),
    ]:
        out = read_image(tmp_path / name)
        assert out.shape == (24, 32, 3) and out.dtype == np.uint8, name
        np.testing.assert_array_equal(out, expected, err_msg=name)


def test_read_float_tiff_refused(tmp_path):
    cv2.imwrite(str(tmp_path / "f.tif"), make_texture(8, 8).astype(np.float32))
    with pytest.raises(ImageError, match="f.tif: unsupported pixel type float32"):
        read_image(tmp_path / "f.tif")


def test_bad_files_raise_naming_the_file(tmp_path):
    for name, message in write_bad_images(tmp_path).items():
        with pytest.raises(ImageError, match=message) as info:
            read_image(tmp_path / name)
        assert str(info.value).startswith(f"{tmp_path / name}: ")
        assert "\n" not in str(info.value)
    with pytest.raises(ImageError, match="no such file"):
        read_image(tmp_path / "gone.png")


def test_jpeg_end_is_found_by_walking_its_segments(tmp_path):
    image = make_texture(60, 80, seed=4)
    plain = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()
    progressive = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    (tmp_path / "plain.jpg").write_bytes(plain)
    expected = read_image(tmp_path / "plain.jpg")
    # A phone's motion photo: a video after the end-of-image marker.
    (tmp_path / "motion.jpg").write_bytes(plain + b"\x00\x00\x00\x18ftypmp42" + bytes(9000))
    np.testing.assert_array_equal(read_image(tmp_path / "motion.jpg"), expected)
    (tmp_path / "progressive.jpg").write_bytes(progressive)
    assert read_image(tmp_path / "progressive.jpg").shape == (60, 80, 3)
    # An EXIF-like segment holding a thumbnail's end marker does not hide a truncation.
    thumbnail = b"Exif\x00\x00" + plain[:40] + b"\xff\xd9"
    segment = b"\xff\xe1" + (len(thumbnail) + 2).to_bytes(2, "big") + thumbnail
    with_exif = plain[:2] + segment + plain[2:]
    (tmp_path / "exif.jpg").write_bytes(with_exif)
    np.testing.assert_array_equal(read_image(tmp_path / "exif.jpg"), expected)
    for data in (with_exif[: len(with_exif) - 300], progressive[: len(progressive) // 2]):
        (tmp_path / "cut.jpg").write_bytes(data)
        with pytest.raises(ImageError, match="truncated JPEG"):
            read_image(tmp_path / "cut.jpg")


def test_unreadable_file(tmp_path, monkeypatch):
    """No read permission (faked: root reads any file) fails this image with a clear error."""
    path = write_image(tmp_path / "secret.png", make_texture(8, 8))

    def no_permission(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(images, "open", no_permission, raising=False)
    with pytest.raises(ImageError, match=r"secret.png: cannot read \(Permission denied\)"):
        read_image(path)


def test_jpeg_header_size_checked(tmp_path, monkeypatch):
    """The pixel limit is checked on the JPEG header too, before decoding."""
    path = write_image(tmp_path / "big.jpg", make_texture(40, 60))
    monkeypatch.setattr(images, "MAX_PIXELS", 60 * 40 - 1)
    monkeypatch.setattr(images.cv2, "imdecode", lambda *args: pytest.fail("decoded"))
    with pytest.raises(ImageError, match="60x40 pixels exceeds"):
        read_image(path)


def test_resize_max():
    image = make_texture(80, 100)
    same, scale = resize_max(image, 200)  # never upscales
    assert same is image and tuple(scale) == (1, 1)
    assert resize_max(image, None)[0] is image
    small, scale = resize_max(image, 50)
    assert small.shape == (40, 50, 3)
    np.testing.assert_allclose(scale, [0.5, 0.5])
    # Pixel (0, 0) of the half-size image is the mean of original pixels 0..1 (centre 0.5).
    np.testing.assert_allclose(small[0, 0], image[:2, :2].mean((0, 1)), atol=0.5)
