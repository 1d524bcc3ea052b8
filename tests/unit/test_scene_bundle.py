"""Scene bundle intake: zips and XML references that leave the bundle, are missing or
malformed are rejected with a SceneError naming the problem; valid bundles load."""
from __future__ import annotations

import shutil
import stat
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

import services.scene.bundle as bundle_module
from services.scene.bundle import SceneError, check_references, extract_zip, resolve_scene
from services.scene.loader import load_scene

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes" / "cornell-xml"

SENSOR = """
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="8"/></film>
    </sensor>"""


def write_scene(folder: Path, body: str, name: str = "scene.xml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(f'<scene version="3.0.0">{SENSOR}\n{body}\n</scene>\n')
    return path


def obj_shape(filename: str) -> str:
    return f'<shape type="obj" id="thing"><string name="filename" value="{filename}"/></shape>'


def make_zip(path: Path, entries: dict[str, bytes], symlinks: dict[str, str] = {}) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(zipfile.ZipInfo(name), data)
        for name, target in symlinks.items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            archive.writestr(info, target)
    return path


def scene_xml_bytes() -> bytes:
    return (DATA / "scene.xml").read_bytes()


# --- zips ---------------------------------------------------------------------------


@pytest.mark.parametrize("entries, symlinks, expected", [
    ({"scene.xml": b"<scene/>", "../evil": b"x"}, {}, "'../evil' contains '..'"),
    ({"scene.xml": b"<scene/>", "meshes/../../evil": b"x"}, {}, "contains '..'"),
    ({"scene.xml": b"<scene/>", "/etc/evil": b"x"}, {}, "'/etc/evil' is an absolute path"),
    ({"scene.xml": b"<scene/>", "C:/evil": b"x"}, {}, "is an absolute path"),
    ({"scene.xml": b"<scene/>"}, {"mesh.obj": "/etc/passwd"}, "'mesh.obj' is a symbolic link"),
    ({"a.xml": b"<scene/>", "b.xml": b"<scene/>"}, {},
     "holds 2 .xml files at its root (a.xml, b.xml) and a.xml, b.xml are each included by no other"),
    ({"a.xml": b'<scene><include filename="b.xml"/></scene>', "b.xml": b'<scene><include filename="a.xml"/></scene>'},
     {}, "(a.xml, b.xml) and each is included by another (a cycle)"),
    ({"mesh.obj": b"v 0 0 0"}, {}, "must hold the scene's .xml at its root; found none"),
    ({"inner/scene.xml": b"<scene/>"}, {}, "subfolders: ['inner/scene.xml']"),
    ({"scene.xml": b"<scene/>", "mesh": b"x", "mesh/a.obj": b"x"}, {}, "cannot unpack"),
])
def test_bad_zip_entries_are_rejected_naming_the_entry(tmp_path, entries, symlinks, expected):
    archive = make_zip(tmp_path / "bundle.zip", entries, symlinks)
    with pytest.raises(SceneError) as error:
        extract_zip(archive, tmp_path / "out")
    assert expected in str(error.value)
    assert not (tmp_path / "out").exists(), "nothing is left behind after a rejected bundle"
    assert not (tmp_path / "evil").exists() and not (tmp_path.parent / "evil").exists()


def _patch_entry_headers(path: Path, name: str, flag_bits: int | None = None, method: int | None = None) -> None:
    """Rewrite an entry's general-purpose flags or compression method in both its
    local and its central header, as another zip tool would have written them:
    Python's zipfile writes neither encrypted nor Deflate64 entries."""
    data = bytearray(path.read_bytes())
    encoded = name.encode()
    for signature, flags_at, method_at, name_at in ((b"PK\x03\x04", 6, 8, 30), (b"PK\x01\x02", 8, 10, 46)):
        at = data.find(signature)
        while at >= 0 and data[at + name_at:at + name_at + len(encoded)] != encoded:
            at = data.find(signature, at + 1)
        assert at >= 0, f"no {signature!r} header for {name}"
        if flag_bits is not None:
            data[at + flags_at:at + flags_at + 2] = flag_bits.to_bytes(2, "little")
        if method is not None:
            data[at + method_at:at + method_at + 2] = method.to_bytes(2, "little")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("headers, expected", [
    ({"flag_bits": 0x1}, "'mesh.obj' is encrypted: a bundle takes no password"),
    ({"method": 9}, "'mesh.obj' uses compression method 9, which cannot be read here; zip it with one of stored"),
])
def test_entries_that_cannot_be_read_are_rejected_before_unpacking(tmp_path, headers, expected):
    archive = make_zip(tmp_path / "bundle.zip", {"scene.xml": b"<scene/>", "mesh.obj": b"v 0 0 0"})
    _patch_entry_headers(archive, "mesh.obj", **headers)
    with pytest.raises(SceneError) as error:
        extract_zip(archive, tmp_path / "out")
    assert expected in str(error.value)
    assert not (tmp_path / "out").exists()


def test_zip_over_the_size_limit_is_rejected_even_when_headers_lie(tmp_path):
    archive = make_zip(tmp_path / "big.zip", {"scene.xml": b"<scene/>", "data.bin": b"\0" * 5000})
    with pytest.raises(SceneError, match="more than the limit of 4096 bytes"):
        extract_zip(archive, tmp_path / "out", max_total_bytes=4096)
    # Shrink the declared size in both headers: the count while extracting still stops it.
    raw = bytearray(archive.read_bytes())
    for offset in (i for i in range(len(raw) - 4) if raw[i:i + 4] in (b"PK\x03\x04", b"PK\x01\x02")):
        size_at = offset + (22 if raw[offset + 2] == 3 else 24)
        if int.from_bytes(raw[size_at:size_at + 4], "little") == 5000:
            raw[size_at:size_at + 4] = (100).to_bytes(4, "little")
    archive.write_bytes(bytes(raw))
    with pytest.raises(SceneError, match="more than the limit|corrupt"):
        extract_zip(archive, tmp_path / "out2", max_total_bytes=4096)


def test_not_a_zip_and_non_empty_destination_are_clear_errors(tmp_path):
    fake = tmp_path / "fake.zip"
    fake.write_text("hello")
    with pytest.raises(SceneError, match="fake.zip is not a readable zip file"):
        extract_zip(fake, tmp_path / "out")
    archive = make_zip(tmp_path / "ok.zip", {"scene.xml": scene_xml_bytes()})
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "other").write_text("x")
    with pytest.raises(SceneError, match="not an empty folder"):
        extract_zip(archive, tmp_path / "busy")


def test_valid_zip_bundle_extracts_and_loads(tmp_path):
    entries = {
        "scene.xml": scene_xml_bytes(),
        "parts/materials.xml": (DATA / "parts" / "materials.xml").read_bytes(),
        "meshes/": b"",
        "parts/": b"",
        "meshes/block.obj": (DATA / "meshes" / "block.obj").read_bytes(),
    }
    archive = make_zip(tmp_path / "cornell.zip", entries)
    xml_path = extract_zip(archive, tmp_path / "bundle")
    assert xml_path == tmp_path / "bundle" / "scene.xml"
    assert (tmp_path / "bundle" / "meshes" / "block.obj").read_bytes() == entries["meshes/block.obj"]
    loaded = load_scene(archive, resolution=(16, 12))
    assert loaded.film_size == (16, 12)
    assert {"block", "glass_ball", "sensor"} <= loaded.object_ids


def test_a_zip_whose_includes_lie_beside_its_scene_takes_the_one_none_includes(tmp_path):
    """As `pathfarm submit` packs an .xml whose include sits in the same folder."""
    entries = {
        "scene.xml": scene_xml_bytes().replace(b"parts/materials.xml", b"materials.xml"),
        "materials.xml": (DATA / "parts" / "materials.xml").read_bytes(),
        "meshes/block.obj": (DATA / "meshes" / "block.obj").read_bytes(),
        "notes/readme.xml": b"not xml at all",  # malformed, and not at the root: no candidate
    }
    archive = make_zip(tmp_path / "beside.zip", entries)
    assert extract_zip(archive, tmp_path / "bundle") == tmp_path / "bundle" / "scene.xml"
    loaded = load_scene(archive, resolution=(16, 12))
    assert {"block", "glass_ball", "sensor"} <= loaded.object_ids

    nested = dict(entries, **{"parts/lights.xml": b'<scene><include filename="materials.xml"/></scene>'})
    nested["scene.xml"] = entries["scene.xml"].replace(b'"materials.xml"', b'"parts/lights.xml"')
    archive = make_zip(tmp_path / "nested.zip", nested)  # included from a subfolder, found at the bundle's root
    assert extract_zip(archive, tmp_path / "nested") == tmp_path / "nested" / "scene.xml"

    # A variant in a subfolder that includes the scene does not make the scene an include.
    variant = dict(entries, **{"variants/closeup.xml": b'<scene><include filename="scene.xml"/></scene>'})
    archive = make_zip(tmp_path / "variant.zip", variant)
    assert extract_zip(archive, tmp_path / "variant") == tmp_path / "variant" / "scene.xml"


# --- references in the XML -------------------------------------------------------


def test_the_example_bundle_passes_and_names_its_files():
    document = check_references(DATA / "scene.xml")
    names = sorted(p.relative_to(DATA.resolve()).as_posix() for p in document.files)
    assert names == ["meshes/block.obj", "parts/materials.xml"]
    # The include is inlined and references are the checked absolute paths.
    assert document.root.find("include") is None
    assert [b.get("id") for b in document.root.findall("bsdf")] == ["white", "red", "green", "glass"]
    filename = document.root.find("shape[@id='block']/string[@name='filename']").get("value")
    assert filename == str((DATA / "meshes" / "block.obj").resolve())
    # $spp and $res were substituted from <default>.
    assert document.root.find("sensor/sampler/integer").get("value") == "16"


@pytest.mark.parametrize("reference, expected", [
    ("/etc/passwd", "absolute paths are not allowed"),
    ("../x.obj", "'..' is not allowed"),
    ("meshes/../../x.obj", "'..' is not allowed"),
    ("missing.obj", "file not found in the bundle"),
    ("meshes", "not a regular file"),
])
def test_bad_file_references_are_rejected_with_file_line_and_attribute(tmp_path, reference, expected):
    bundle = tmp_path / "bundle"
    (bundle / "meshes").mkdir(parents=True)
    (tmp_path / "x.obj").write_text("v 0 0 0\n")
    xml_path = write_scene(bundle, obj_shape(reference))
    with pytest.raises(SceneError) as error:
        check_references(xml_path)
    message = str(error.value)
    assert expected in message
    line = next(i for i, text in enumerate(xml_path.read_text().splitlines(), 1) if "filename" in text)
    assert f"scene.xml line {line}" in message and repr(reference) in message


def test_symlink_leaving_the_bundle_is_rejected_but_one_inside_is_fine(tmp_path):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    shutil.copy(DATA / "meshes" / "block.obj", tmp_path / "outside.obj")
    shutil.copy(DATA / "meshes" / "block.obj", bundle / "inside.obj")
    (bundle / "escape.obj").symlink_to(tmp_path / "outside.obj")
    (bundle / "alias.obj").symlink_to(bundle / "inside.obj")
    (bundle / "linked_dir").symlink_to(tmp_path)
    with pytest.raises(SceneError, match="'escape.obj'.*a symbolic link leads outside the bundle"):
        check_references(write_scene(bundle, obj_shape("escape.obj")))
    with pytest.raises(SceneError, match="symbolic link leads outside the bundle"):
        check_references(write_scene(bundle, obj_shape("linked_dir/outside.obj")))
    document = check_references(write_scene(bundle, obj_shape("alias.obj")))
    assert document.files == [bundle.resolve() / "alias.obj"]  # by the name the scene uses


def test_every_kind_of_file_reference_is_checked(tmp_path):
    bundle = tmp_path / "bundle"
    body = ('<bsdf type="diffuse"><texture type="bitmap" name="reflectance">'
            '<string name="filename" value="textures/wood.png"/></texture></bsdf>')
    with pytest.raises(SceneError, match="'textures/wood.png'.*file not found"):
        check_references(write_scene(bundle, body))
    body = '<emitter type="envmap"><string name="filename" value="/tmp/sky.exr"/></emitter>'
    with pytest.raises(SceneError, match="absolute paths"):
        check_references(write_scene(bundle, body))
    # A string parameter not called filename, but whose value names a file.
    body = '<shape type="ply" id="p"><string name="source_file" value="../../secret.ply"/></shape>'
    with pytest.raises(SceneError, match="'..' is not allowed"):
        check_references(write_scene(bundle, body))
    body = '<shape type="sphere"><bsdf type="conductor"><spectrum name="eta" filename="/etc/eta.spd"/></bsdf></shape>'
    with pytest.raises(SceneError, match="<spectrum> filename='/etc/eta.spd': absolute paths"):
        check_references(write_scene(bundle, body))


def test_includes_are_followed_and_checked(tmp_path):
    bundle = tmp_path / "bundle"
    (bundle / "parts").mkdir(parents=True)
    (tmp_path / "outside.xml").write_text('<scene version="3.0.0"/>')
    with pytest.raises(SceneError, match="<include> filename='../outside.xml': '..' is not allowed"):
        check_references(write_scene(bundle, '<include filename="../outside.xml"/>'))
    (bundle / "parts" / "thing.xml").write_text('<scene version="3.0.0">\n'
                                                '  <shape type="obj"><string name="filename" value="nope.obj"/></shape>\n'
                                                '</scene>\n')
    with pytest.raises(SceneError, match=r"parts/thing.xml line 2, <string> 'filename' value='nope.obj': file not found"):
        check_references(write_scene(bundle, '<include filename="parts/thing.xml"/>'))
    (bundle / "loop.xml").write_text('<scene version="3.0.0"><include filename="loop.xml"/></scene>')
    with pytest.raises(SceneError, match="includes nest deeper than"):
        check_references(write_scene(bundle, '<include filename="loop.xml"/>'))


def test_a_default_an_include_defines_serves_what_follows_the_include(tmp_path):
    """As Mitsuba reads it, in document order: settings.xml's $res sizes the film of the
    file that includes it; before the include it is not defined yet."""
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "settings.xml").write_text('<scene version="3.0.0"><default name="res" value="64"/></scene>')
    film = '<film type="hdrfilm"><integer name="width" value="$res"/></film>'
    document = check_references(write_scene(bundle, f'<include filename="settings.xml"/>{film}'))
    assert document.root.find("film/integer").get("value") == "64"
    with pytest.raises(SceneError, match=r"value='\$res' uses \$res, which no <default name='res'> defines"):
        check_references(write_scene(bundle, f'{film}<include filename="settings.xml"/>'))


def test_includes_that_fan_out_are_bounded(tmp_path):
    """Each level including the next three times: 3^9 loads from ten tiny files,
    refused at the 257th load instead of flattened."""
    bundle = tmp_path / "bundle"
    (bundle / "parts").mkdir(parents=True)
    for level in range(9):
        body = "".join(f'<include filename="level{level + 1}.xml"/>' for _ in range(3))
        (bundle / "parts" / f"level{level}.xml").write_text(f'<scene version="3.0.0">{body}</scene>')
    (bundle / "parts" / "level9.xml").write_text('<scene version="3.0.0"/>')
    with pytest.raises(SceneError, match="includes files more than 256 times"):
        check_references(write_scene(bundle, '<include filename="parts/level0.xml"/>'))


def _nested_twosided(levels: int, inner: str = "") -> str:
    return '<bsdf type="twosided">' * levels + inner + "</bsdf>" * levels


def test_elements_nested_past_the_limit_are_refused_not_a_recursion_error(tmp_path):
    with pytest.raises(SceneError, match="scene.xml line 6: elements nest deeper than 64"):
        check_references(write_scene(tmp_path / "one", _nested_twosided(1200)))
    # the limit holds with the includes inlined, each file under it
    bundle = tmp_path / "two"
    write_scene(bundle, _nested_twosided(40), name="inner.xml")
    with pytest.raises(SceneError, match="with its includes inlined, elements nest deeper than 64"):
        check_references(write_scene(bundle, _nested_twosided(40, '<include filename="inner.xml"/>')))


def test_the_xml_parsed_in_all_is_bounded_counting_each_inclusion(tmp_path, monkeypatch):
    monkeypatch.setattr(bundle_module, "MAX_SCENE_XML_BYTES", 20_000)
    bundle = tmp_path / "bundle"
    big = write_scene(bundle, f'<string name="note" value="{"a" * 4000}"/>', name="big.xml")
    assert 4000 < big.stat().st_size < 5000
    check_references(write_scene(bundle, '<include filename="big.xml"/>' * 3))
    with pytest.raises(SceneError, match="big.xml: the scene's XML with its includes .* is more than"):
        check_references(write_scene(bundle, '<include filename="big.xml"/>' * 5))


# --- images ---------------------------------------------------------------------------


def bitmap_texture(filename: str) -> str:
    return (f'<bsdf type="diffuse"><texture type="bitmap" name="reflectance">'
            f'<string name="filename" value="{filename}"/></texture></bsdf>')


def envmap(filename: str) -> str:
    return f'<emitter type="envmap"><string name="filename" value="{filename}"/></emitter>'


def write_image(path: Path, image_format: str, width: int = 13, height: int = 7) -> Path:
    """A width x height image in `image_format` (as Mitsuba names it) at `path`, whatever
    its name, written by OpenCV, Pillow (TGA, with the TGA 2.0 footer) or pathfarm."""
    import io

    import cv2
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(7).random((height, width, 3), np.float32)
    if image_format == "OpenEXR":
        from services.store.exr import write_exr

        write_exr(path.with_suffix(".exr"), {"color": pixels})
        path.with_suffix(".exr").rename(path)
    elif image_format == "TGA":
        data = io.BytesIO()
        Image.fromarray((pixels * 255).astype(np.uint8)).save(data, format="TGA")
        path.write_bytes(data.getvalue())
    else:
        extension = {"PNG": ".png", "JPEG": ".jpg", "RGBE": ".hdr", "PFM": ".pfm", "PPM": ".ppm", "BMP": ".bmp",
                     "PGM": ".pgm", "TIFF": ".tiff"}[image_format]
        ok, data = cv2.imencode(extension, pixels if image_format in ("RGBE", "PFM") else
                                (pixels * 255).astype(np.uint8)[..., : 1 if image_format == "PGM" else 3])
        assert ok
        path.write_bytes(data.tobytes())
    return path


def png_declaring(width: int, height: int) -> bytes:
    """A PNG of a few dozen bytes whose header declares width x height: Mitsuba allocates
    for the header before it inflates a byte."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("image_format", ["PNG", "JPEG", "OpenEXR", "RGBE", "PFM", "PPM", "BMP", "TGA"])
def test_an_image_is_told_by_its_content_and_sized_as_mitsuba_reads_it(tmp_path, image_format):
    """Mitsuba's Bitmap reads the format from the file's first bytes, not its name."""
    from services.mitsuba_env import mitsuba

    path = write_image(tmp_path / "image.bin", image_format)
    assert bundle_module.image_size(path) == (13, 7)
    assert tuple(mitsuba().Bitmap(str(path)).size()) == (13, 7)


def test_a_file_of_no_format_mitsuba_reads_has_no_image_size(tmp_path):
    """Mitsuba refuses these as of no format it knows: a PGM, a TIFF, a TGA without the
    TGA 2.0 footer (Mitsuba's one sign of a TGA), text, a PNG signature cut short, nothing."""
    from services.mitsuba_env import mitsuba

    tga = write_image(tmp_path / "tga.bin", "TGA").read_bytes()
    files = [write_image(tmp_path / "image.pgm", "PGM"), write_image(tmp_path / "image.tiff", "TIFF"),
             tmp_path / "old.tga", tmp_path / "mesh.obj", tmp_path / "broken.png", tmp_path / "empty.png"]
    files[2].write_bytes(tga[:-26])
    files[3].write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    files[4].write_bytes(b"\x89PNG not really")
    files[5].write_bytes(b"")
    for path in files:
        assert bundle_module.image_size(path) is None, path.name
        with pytest.raises(RuntimeError):
            mitsuba().Bitmap(str(path))


def rgbe(header_lines: list[bytes], width: int = 13, height: int = 7) -> bytes:
    return b"#?RADIANCE\n" + b"".join(line + b"\n" for line in header_lines) + b"\x10\x10\x10\x80" * (width * height)


@pytest.mark.parametrize("data", [
    # Mitsuba takes the first line that splits at spaces and commas into "-Y h +X w"
    rgbe([b"FORMAT=32-bit_rle_rgbe", b"+Y 1 +X 1", b"-Y\t1\t+X\t1", b"", b"-Y 7 +X 13"]),
    rgbe([b"FORMAT=32-bit_rle_rgbe", b"-Y 1 +X 1 \r", b"", b"-Y,7,+X,13"]),  # a '\r' stays in the line
    rgbe([b"FORMAT=32-bit_rle_rgbe\r", b"\r", b"-Y 7 +X 13\r"]),
    b"PF 13 7 -1\n" + np.zeros(13 * 7 * 3, np.float32).tobytes(),
    b"Pf\n13\n7\n-1.0\n" + np.zeros(13 * 7, np.float32).tobytes(),
    b"P6 13 7 255\n" + bytes(13 * 7 * 3),
])
def test_a_header_is_read_as_mitsuba_reads_it(tmp_path, data):
    """Where intake and Mitsuba read a header differently, a file can declare a small image
    to one and a huge one to the other."""
    from services.mitsuba_env import mitsuba

    path = tmp_path / "image"
    path.write_bytes(data)
    assert bundle_module.image_size(path) == (13, 7)
    assert tuple(mitsuba().Bitmap(str(path)).size()) == (13, 7)


def test_a_tga_width_is_signed_as_mitsuba_reads_it(tmp_path):
    """Mitsuba casts a TGA's int16 width to uint32 (its log says 4294967294x1 for this one,
    which it is not asked to load here: 12 GB): Pillow said 65534x1."""
    path = tmp_path / "wide.tga"
    path.write_bytes(bytes([0, 0, 2]) + bytes(9) + struct.pack("<hhBB", -2, 1, 24, 0) + bytes(30)
                     + bytes(8) + b"TRUEVISION-XFILE.\0")
    assert bundle_module.image_size(path) == (4294967294, 1)


def test_images_over_the_pixel_limit_are_refused_before_mitsuba_decodes_them(tmp_path, monkeypatch):
    """A PNG of zeros compresses a thousandfold: a 40000x40000 one is 1.6 MB to upload
    and 25 GB once Mitsuba holds it in floats."""
    import cv2

    from services.settings import get_settings

    monkeypatch.setenv("PATHFARM_LIMIT_IMAGE_PIXELS", str(100 * 100))
    get_settings.cache_clear()
    try:
        bundle = tmp_path / "bundle"
        (bundle / "textures").mkdir(parents=True)
        cv2.imwrite(str(bundle / "textures" / "small.png"), np.zeros((100, 100, 3), np.uint8))
        cv2.imwrite(str(bundle / "textures" / "big.png"), np.zeros((100, 101, 3), np.uint8))
        check_references(write_scene(bundle, bitmap_texture("textures/small.png")))
        with pytest.raises(SceneError, match=r"'textures/big.png'.*101x100, 10,100 pixels, which makes the scene's "
                                             r"images 10,100 pixels in all, over the limit of 10,000"):
            check_references(write_scene(bundle, bitmap_texture("textures/big.png")))
        with pytest.raises(SceneError, match=r"'textures/big.png'.*over the limit of 10,000"):
            check_references(write_scene(bundle, envmap("textures/big.png")))
        # all of them together, and a file once for each plugin that names it: Mitsuba
        # decodes it for each (only a <ref> shares one)
        cv2.imwrite(str(bundle / "textures" / "half.png"), np.zeros((50, 100, 3), np.uint8))
        check_references(write_scene(bundle, bitmap_texture("textures/half.png") * 2))
        with pytest.raises(SceneError, match=r"'textures/half.png'.*15,000 pixels in all"):
            check_references(write_scene(bundle, bitmap_texture("textures/half.png") * 3))
        shared = ('<texture type="bitmap" id="half"><string name="filename" value="textures/half.png"/></texture>'
                  + '<bsdf type="diffuse"><ref name="reflectance" id="half"/></bsdf>' * 3)
        check_references(write_scene(bundle, shared))
        (bundle / "textures" / "other.png").write_bytes((bundle / "textures" / "half.png").read_bytes())
        with pytest.raises(SceneError, match=r"'textures/small.png'.*20,000 pixels in all"):
            check_references(write_scene(bundle, bitmap_texture("textures/half.png")
                                         + bitmap_texture("textures/other.png") + bitmap_texture("textures/small.png")))
        (bundle / "textures" / "broken.png").write_bytes((bundle / "textures" / "half.png").read_bytes()[:12])
        with pytest.raises(SceneError, match=r"'textures/broken.png'.*not a readable PNG image: its first chunk is "
                                             r"not IHDR"):
            check_references(write_scene(bundle, bitmap_texture("textures/broken.png")))
    finally:
        get_settings.cache_clear()


@pytest.mark.parametrize("name", ["huge.bin", "huge.txt", "huge", "huge.jpg"])
@pytest.mark.parametrize("plugin", [bitmap_texture, envmap])
def test_an_image_is_bounded_whatever_its_name_says(tmp_path, name, plugin):
    """Mitsuba loads a PNG named anything, so the bound reads the content."""
    bundle = tmp_path / "bundle"
    (bundle / "textures").mkdir(parents=True)
    (bundle / "textures" / name).write_bytes(png_declaring(40000, 40000))
    with pytest.raises(SceneError, match=rf"'textures/{name}': the image is 40000x40000, 1,600,000,000 pixels, "
                                         rf"which makes the scene's images 1,600,000,000 pixels in all, over the "
                                         rf"limit of 134,217,728 \(PATHFARM_LIMIT_IMAGE_PIXELS\)"):
        check_references(write_scene(bundle, plugin(f"textures/{name}")))


def test_a_small_image_under_any_name_loads(tmp_path):
    from services.mitsuba_env import mitsuba

    bundle = tmp_path / "bundle"
    write_image(bundle / "textures" / "wood.bin", "PNG", 4, 3)
    write_image(bundle / "sky", "RGBE", 8, 4)
    loaded = load_scene(write_scene(bundle, '<shape type="sphere">' + bitmap_texture("textures/wood.bin") + "</shape>"
                                    + envmap("sky")))
    params = mitsuba().traverse(loaded.scene)
    assert [params[key].shape for key in params.keys() if key.endswith("reflectance.data")] == [(3, 4, 3)]
    assert "EnvironmentMapEmitter" in [str(emitter).split("[")[0] for emitter in loaded.scene.emitters()]


@pytest.mark.parametrize("plugin", [bitmap_texture, envmap])
def test_a_file_that_is_no_image_is_refused_where_an_image_is_loaded(tmp_path, plugin):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "notes.txt").write_text("not an image\n")
    with pytest.raises(SceneError, match=r"scene.xml line 6, 'notes.txt': not an image Mitsuba reads, whatever its "
                                         r"name: .* loads it as PNG, JPEG, OpenEXR, RGBE \(.hdr\), PFM, binary PPM "
                                         r"\(P6\), BMP or TGA 2.0, told by its content, and it is none of them"):
        check_references(write_scene(bundle, plugin("notes.txt")))
    # elsewhere a file is what its plugin makes of it
    check_references(write_scene(bundle, '<shape type="sphere"><string name="notes" value="notes.txt"/></shape>'))


@pytest.mark.parametrize("body", ['<bsdf type="diffuse"><texture type="bitmap" name="reflectance"/></bsdf>',
                                  '<emitter type="envmap"><string name="FileName" value="sky.hdr"/></emitter>'])
def test_a_plugin_that_loads_an_image_must_name_one(tmp_path, body):
    """Mitsuba 3.9 crashes the process on a bitmap texture without a filename."""
    write_image(tmp_path / "sky.hdr", "RGBE", 8, 4)
    with pytest.raises(SceneError, match=r"scene.xml line 6: <(texture type='bitmap'|emitter type='envmap')> names "
                                         r"no image: give it one with <string name=\"filename\""):
        check_references(write_scene(tmp_path, body))


# --- .serialized meshes ---------------------------------------------------------------

TRIANGLE = {"positions": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]]}
QUAD = {"positions": [[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]], "faces": [[0, 1, 2], [0, 2, 3]],
        "normals": [[0, 0, 1]] * 4, "uvs": [[0, 0], [1, 0], [1, 1], [0, 1]]}


def serialized_mesh(positions, faces, normals=None, uvs=None, *, version=4, double=False, name="mesh",
                    declare=None) -> bytes:
    """One mesh of a .serialized file as Mitsuba's `serialized` plugin documents it: the
    format id and version, then a zlib stream of the flags, (version 4) the name, the
    vertex and triangle counts (`declare` writes others) and the data."""
    flags = (0x2000 if double else 0x1000) | (0x0001 if normals else 0) | (0x0002 if uvs else 0)
    vertices, triangles = declare or (len(positions), len(faces))
    stream = struct.pack("<I", flags) + (name.encode() + b"\0" if version == 4 else b"")
    stream += struct.pack("<QQ", vertices, triangles)
    for values in (positions, normals, uvs):
        if values:
            stream += np.asarray(values, "<f8" if double else "<f4").tobytes()
    stream += np.asarray(faces, "<u4").tobytes()
    return struct.pack("<HH", 0x041C, version) + zlib.compress(stream)


def write_serialized(path: Path, meshes: list[bytes], version: int = 4) -> Path:
    """The meshes one after another, then the table of their offsets and their count."""
    offsets = np.cumsum([0] + [len(mesh) for mesh in meshes[:-1]])
    table = np.asarray(offsets, "<u8" if version == 4 else "<u4").tobytes() + struct.pack("<I", len(meshes))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"".join(meshes) + table)
    return path


def serialized_shape(filename: str, shape_index: int | str | None = None) -> str:
    index = "" if shape_index is None else f'<integer name="shape_index" value="{shape_index}"/>'
    return f'<shape type="serialized"><string name="filename" value="{filename}"/>{index}</shape>'


@pytest.mark.parametrize("version", [3, 4])
@pytest.mark.parametrize("double", [False, True])
def test_a_serialized_file_written_to_the_format_loads_in_mitsuba_and_its_headers_are_read(tmp_path, version, double):
    """The writer the tests below use is Mitsuba's format: Mitsuba reads back every mesh of
    the file, and intake reads the counts Mitsuba does."""
    from services.mitsuba_env import mitsuba

    meshes = [serialized_mesh(**mesh, version=version, double=double) for mesh in (TRIANGLE, QUAD)]
    path = write_serialized(tmp_path / "meshes.serialized", meshes, version)
    mi = mitsuba()
    for shape_index, mesh in enumerate((TRIANGLE, QUAD)):
        shape = mi.load_dict({"type": "serialized", "filename": str(path), "shape_index": shape_index})
        assert np.array(shape.vertex_positions_buffer()).tolist() == np.ravel(mesh["positions"]).tolist()
        assert np.array(shape.faces_buffer()).tolist() == np.ravel(mesh["faces"]).tolist()
        if "uvs" in mesh:
            assert np.array(shape.vertex_texcoords_buffer()).tolist() == np.ravel(mesh["uvs"]).tolist()
        header = bundle_module.serialized_mesh_header(path, shape_index)
        assert (header.vertices, header.triangles) == (len(mesh["positions"]), len(mesh["faces"]))
    float_bytes = 8 if double else 4
    assert bundle_module.serialized_mesh_header(path, 1).decoded_bytes == 4 * (3 + 3 + 2) * float_bytes + 2 * 3 * 4
    loaded = load_scene(write_scene(tmp_path, serialized_shape("meshes.serialized")
                                    + serialized_shape("meshes.serialized", 1)))
    assert sorted(shape.face_count() for shape in loaded.scene.shapes()) == [1, 2]


def test_a_serialized_mesh_that_declares_gigabytes_is_refused_before_mitsuba_allocates_it(tmp_path):
    """A few bytes of zlib stream declaring a billion vertices and two billion triangles:
    36 GB that Mitsuba would allocate in the API process that checks the scene."""
    bomb = write_serialized(tmp_path / "bundle" / "meshes" / "bomb.serialized",
                            [serialized_mesh(**TRIANGLE, declare=(10 ** 9, 2 * 10 ** 9))])
    assert bomb.stat().st_size < 100
    with pytest.raises(SceneError, match=r"scene.xml line 6, 'meshes/bomb.serialized' mesh 0: the mesh declares "
                                         r"1,000,000,000 vertices and 2,000,000,000 triangles, 36,000,000,000 bytes "
                                         r"decoded, which makes the scene's .serialized meshes 36,000,000,000 bytes "
                                         r"in all, over the limit of 2,147,483,648 \(PATHFARM_LIMIT_MESH_BYTES\)"):
        check_references(write_scene(tmp_path / "bundle", serialized_shape("meshes/bomb.serialized")))
    # Mitsuba reads the file by its content, not its suffix
    bomb.rename(bomb.with_suffix(".bin"))
    with pytest.raises(SceneError, match=r"'meshes/bomb.bin' mesh 0: the mesh declares 1,000,000,000 vertices"):
        check_references(write_scene(tmp_path / "bundle", serialized_shape("meshes/bomb.bin")))


def test_the_meshes_a_scene_loads_are_bounded_together_once_for_each_shape(tmp_path, monkeypatch):
    """Mitsuba loads a mesh for every shape that names it: three shapes of one mesh are
    three meshes' memory."""
    from services.settings import get_settings

    quad_bytes = 4 * 8 * 4 + 2 * 3 * 4  # 152
    monkeypatch.setenv("PATHFARM_LIMIT_MESH_BYTES", str(2 * quad_bytes))
    get_settings.cache_clear()
    try:
        bundle = tmp_path / "bundle"
        # mesh 0 is a bomb the scene never loads: only the mesh a shape names counts
        write_serialized(bundle / "mixed.serialized", [serialized_mesh(**QUAD, declare=(10 ** 9, 10 ** 9)),
                                                       serialized_mesh(**QUAD)])
        write_serialized(bundle / "quad.serialized", [serialized_mesh(**QUAD)])
        write_serialized(bundle / "other.serialized", [serialized_mesh(**QUAD)])
        check_references(write_scene(bundle, serialized_shape("mixed.serialized", 1)
                                     + serialized_shape("quad.serialized")))
        with pytest.raises(SceneError, match=r"'other.serialized' mesh 0: the mesh declares 4 vertices and 2 "
                                             r"triangles, 152 bytes decoded, which makes the scene's .serialized "
                                             r"meshes 456 bytes in all, over the limit of 304"):
            check_references(write_scene(bundle, serialized_shape("mixed.serialized", 1)
                                         + serialized_shape("quad.serialized") + serialized_shape("other.serialized")))
        with pytest.raises(SceneError, match=r"'quad.serialized' mesh 0: .* 456 bytes in all, over the limit of 304"):
            check_references(write_scene(bundle, serialized_shape("quad.serialized") * 3))
        with pytest.raises(SceneError, match=r"'mixed.serialized' mesh 0: the mesh declares 1,000,000,000 vertices"):
            check_references(write_scene(bundle, serialized_shape("mixed.serialized")))
    finally:
        get_settings.cache_clear()


MESH_V4 = serialized_mesh(**QUAD, name="quad")


@pytest.mark.parametrize("data, shape_index, expected", [
    (MESH_V4[:3], 0, "the file ends inside its 4-byte header"),
    (b"PK\x03\x04" + MESH_V4[4:], 0, "it starts with 0x4b50, not the format id 0x041c"),
    (struct.pack("<HH", 0x041C, 5) + MESH_V4[4:], 0, "it is format version 5; Mitsuba reads versions 3 and 4"),
    (MESH_V4[:4], 0, "the mesh's stream ends inside its name"),
    (MESH_V4[:4] + zlib.compress(b"\0\0\0\0quad\0" + b"\0" * 10), 0,
     "the mesh's stream ends before its vertex and triangle counts"),
    (MESH_V4[:4] + zlib.compress(b"\0\0\0\0" + b"n" * 5000), 0, "the mesh's name is longer than 4096 bytes"),
    (MESH_V4[:4] + b"\x78\x9c" + b"\xff" * 40, 0, "the mesh's zlib stream is corrupt"),
    (MESH_V4 + struct.pack("<QI", 0, 1), 1, "shape_index 1 is out of range: the file holds 1 meshes"),
    (MESH_V4 + struct.pack("<QI", 0, 10 ** 6), 1, "its table of 1000000 mesh offsets is longer than the file"),
    (MESH_V4 + struct.pack("<QQI", 0, 2 ** 63, 2), 1, "the mesh's offset 9223372036854775808 is past the end"),
    # mesh 1 cut short, the table right after its first bytes
    (MESH_V4 + MESH_V4[:6] + struct.pack("<QQI", 0, len(MESH_V4), 2), 1, "the mesh's zlib stream is corrupt"),
], ids=["short-header", "other-format", "version-5", "no-stream", "no-counts", "long-name", "corrupt-stream",
        "index-out-of-range", "table-past-start", "offset-past-end", "mesh-cut-short"])
def test_a_broken_serialized_file_is_refused_naming_it(tmp_path, data, shape_index, expected):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "broken.serialized").write_bytes(data)
    with pytest.raises(SceneError) as error:
        check_references(write_scene(bundle, serialized_shape("broken.serialized", shape_index)))
    assert f"'broken.serialized' mesh {shape_index}: not a readable .serialized mesh: {expected}" in str(error.value)


def test_a_serialized_file_cut_anywhere_is_a_scene_error(tmp_path):
    """Whatever byte an upload stops at, intake answers with a SceneError (a 4xx), never
    another exception (a 500)."""
    whole = write_serialized(tmp_path / "whole.serialized", [serialized_mesh(**TRIANGLE), serialized_mesh(**QUAD)])
    data = whole.read_bytes()
    bundle = tmp_path / "bundle"
    scene = write_scene(bundle, serialized_shape("cut.serialized") + serialized_shape("cut.serialized", 1))
    for length in range(len(data)):
        (bundle / "cut.serialized").write_bytes(data[:length])
        with pytest.raises(SceneError, match="'cut.serialized' mesh [01]: not a readable .serialized mesh: "):
            check_references(scene)
    (bundle / "cut.serialized").write_bytes(data)
    check_references(scene)


@pytest.mark.parametrize("value", ["-1", "1.0", "+1", "x", "1" * 40])
def test_a_shape_index_that_is_no_mesh_index_is_refused(tmp_path, value):
    write_serialized(tmp_path / "quad.serialized", [serialized_mesh(**QUAD)])
    with pytest.raises(SceneError) as error:
        check_references(write_scene(tmp_path, serialized_shape("quad.serialized", value)))
    assert f"scene.xml line 6: shape_index='{value}' is not a mesh index" in str(error.value)


def test_malformed_xml_names_line_and_column(tmp_path):
    path = tmp_path / "scene.xml"
    path.write_text('<scene version="3.0.0">\n  <shape type="sphere">\n    <float name="radius" value="1">\n  </shape>\n</scene>\n')
    with pytest.raises(SceneError, match=r"scene.xml is not well-formed XML: mismatched tag at line 4, column 5"):
        check_references(path)
    path.write_text("")
    with pytest.raises(SceneError, match="not well-formed XML: no element found at line 1"):
        check_references(path)
    path.write_text('<shape type="sphere"/>')
    with pytest.raises(SceneError, match="root element is <shape>, expected <scene>"):
        check_references(path)


def test_doctype_and_entities_are_refused(tmp_path):
    path = tmp_path / "scene.xml"
    path.write_text('<?xml version="1.0"?>\n<!DOCTYPE scene [<!ENTITY a "aaaaaaaaaa">]>\n<scene version="3.0.0">&a;</scene>')
    with pytest.raises(SceneError, match="line 2: DOCTYPE/ENTITY declarations are not allowed"):
        check_references(path)


def test_unknown_plugins_elements_and_parameters_are_named(tmp_path):
    with pytest.raises(SceneError) as error:
        check_references(write_scene(tmp_path / "a", '<shape type="spherex" id="s"/>'))
    assert "scene.xml line 6: unknown shape plugin type 'spherex'" in str(error.value)
    with pytest.raises(SceneError, match="'diffuse' is a BSDF plugin, not a shape"):
        check_references(write_scene(tmp_path / "b", '<shape type="diffuse"/>'))
    with pytest.raises(SceneError, match="line 6: unknown element <shapes>"):
        check_references(write_scene(tmp_path / "c", '<shapes type="sphere"/>'))
    with pytest.raises(SceneError, match=r"line 6: <path> \(an extra search folder\) is not allowed"):
        check_references(write_scene(tmp_path / "e", '<path value="/etc"/>'))
    with pytest.raises(SceneError, match=r"uses \$radius, which no <default name='radius'> defines"):
        check_references(write_scene(tmp_path / "d", '<shape type="sphere"><float name="radius" value="$radius"/></shape>'))
    instanced = ('<shape type="shapegroup" id="g"><shape type="sphere"/></shape>'
                 '<shape type="instance"><ref id="g"/></shape>')
    with pytest.raises(SceneError, match=r"line 6: <shape type='shapegroup'> \(instancing\) is not supported"):
        check_references(write_scene(tmp_path / "f", instanced))


def test_mitsuba_load_errors_are_trimmed_to_the_users_line(tmp_path):
    body = '<shape type="sphere" id="ball">\n    <float name="radiusx" value="1"/>\n</shape>'
    xml_path = write_scene(tmp_path, body)
    with pytest.raises(SceneError) as error:
        load_scene(xml_path)
    message = str(error.value)
    assert message.startswith("scene.xml line 6: ")
    assert 'unreferenced property in shape plugin of type "sphere"' in message
    assert "parser.cpp" not in message and "string (line" not in message
    body = '<bsdf type="diffuse"><rgb name="reflectance" value="red"/></bsdf>'
    with pytest.raises(SceneError, match=r'scene.xml line 6: could not parse RGB value "red"'):
        load_scene(write_scene(tmp_path / "rgb", body))


def test_scene_argument_forms(tmp_path):
    assert resolve_scene("builtin:studio").builtin_name == "studio"
    with pytest.raises(SceneError, match="unknown built-in scene 'builtin:nope'; built-ins: builtin:cornell-glass"):
        resolve_scene("builtin:nope")
    with pytest.raises(SceneError, match="does not exist"):
        resolve_scene(tmp_path / "absent.xml")
    (tmp_path / "scene.obj").write_text("v 0 0 0")
    with pytest.raises(SceneError, match="neither an .xml file, a .zip bundle nor builtin:NAME"):
        resolve_scene(tmp_path / "scene.obj")
    source = resolve_scene(DATA / "scene.xml")
    assert source.bundle_root == DATA and not source.is_builtin


def test_a_scene_without_sensor_is_refused(tmp_path):
    path = tmp_path / "scene.xml"
    path.write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    with pytest.raises(SceneError, match="the scene has no <sensor>"):
        load_scene(path)


def test_valid_xml_bundle_renders(tmp_path):
    from services.mitsuba_env import mitsuba

    mi = mitsuba()
    loaded = load_scene(DATA / "scene.xml", resolution=(16, 12))
    image = np.array(mi.render(loaded.scene, spp=4, seed=1))
    assert image.shape == (12, 16, 3)
    assert np.isfinite(image).all() and image.mean() > 0.05
