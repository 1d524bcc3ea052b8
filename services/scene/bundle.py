"""Scene bundle intake (DESIGN.md, "Security of scene bundles").

A SCENE is a Mitsuba 3 XML file (its folder is the bundle), a .zip whose scene is the
one .xml at its root that no other includes (`find_scene_xml`), or `builtin:NAME`.
Every file the XML names, through includes too, must be a regular file inside the
bundle: absolute paths, `..`, links that leave the bundle and missing files are
rejected here, before Mitsuba reads anything, with a message that names the file, the
line and the attribute.

`check_references` returns the scene as one flattened XML tree (includes inlined,
`<default>` parameters substituted, every file reference replaced by the checked
absolute path) that the loader rewrites and hands to Mitsuba.
"""
from __future__ import annotations

import os
import re
import shutil
import stat
import struct
import tempfile
import xml.etree.ElementTree as ET
import xml.parsers.expat
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from services.settings import get_settings

BUILTIN_PREFIX = "builtin:"
MAX_ZIP_ENTRIES = 10_000
MAX_INCLUDE_DEPTH = 16
# Includes can fan out (each file including the next several times): bound the total
# work, not only the nesting, or 17 files of a few bytes take hours to flatten.
MAX_INCLUDE_LOADS = 256
MAX_SCENE_ELEMENTS = 1_000_000
# Elements within elements, includes inlined: Mitsuba's scenes nest a dozen deep at
# most, and the loader copies and indents the tree recursively (1200 nested twosided
# BSDFs raised RecursionError, a 500).
MAX_ELEMENT_DEPTH = 64
# The XML parsed in all, an include counted each time it is included: a 1 MB file
# included 255 times held 255 MB of text in the API's memory, and a 200 MB one that
# compresses to kilobytes would have held 51 GB, inside the upload limit.
MAX_SCENE_XML_BYTES = 64 * 1024 * 1024

# The images a scene loads, whose sizes are read from their headers before Mitsuba decodes
# them (a 40000x40000 PNG of zeros is 1.6 MB, and 25 GB once Mitsuba has it in floats). They
# are read as Mitsuba 3.9's Bitmap reads them, since any difference is a way past the bound:
# the format from the content alone, whatever the file's name (Bitmap::detect_file_format:
# the first 8 bytes, else a TGA 2.0 footer), and each size field as that format's reader
# parses it (Pillow reads a TGA's width as unsigned, Mitsuba as signed and then as uint32:
# -2 is 4294967294 pixels to Mitsuba and 65534 to Pillow).
# The plugins of Mitsuba 3.9 that load a Bitmap, from their <string name="filename">; the
# others that show an image (spot, projector, ...) take it as a nested bitmap texture.
BITMAP_PLUGINS = {("texture", "bitmap"), ("emitter", "envmap")}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_TGA_FOOTER = b"TRUEVISION-XFILE.\0"  # the last 18 bytes of a TGA 2.0 file; Mitsuba reads no other TGA
# The bytes of a text header (RGBE, PFM, PPM) read: Mitsuba reads on until the size, but a
# longer header is no writer's.
_TEXT_HEADER_BYTES = 4096
_C_WHITESPACE = b" \t\n\v\f\r"  # std::isspace in the C locale
# How std::stoul/stoull/strtoull read a count: blanks, a sign, then digits up to the first
# other character. A minus wraps around to a count near 2**64.
_C_UNSIGNED = re.compile(rb"[ \t\n\v\f\r]*([+-]?)([0-9]+)")


def _bitmap_format(head: bytes, footer: bytes) -> str | None:
    """The format Mitsuba's Bitmap reads a file as, from its first bytes and its last 18,
    tested in Mitsuba's order; None where Mitsuba refuses the file as of no format it knows
    (it needs 8 bytes to tell)."""
    if len(head) < 8:
        return None
    if head.startswith(b"BM"):
        return "BMP"
    if head.startswith(b"#?"):
        return "RGBE"
    if head.startswith((b"PF", b"Pf")):
        return "PFM"
    if head.startswith(b"P6"):
        return "PPM"
    if head.startswith(b"\xff\xd8"):
        return "JPEG"
    if head.startswith(_PNG_SIGNATURE):
        return "PNG"
    if head.startswith(_EXR_MAGIC):
        return "OpenEXR"
    if footer == _TGA_FOOTER:
        return "TGA"
    return None


def _text_fields(text: bytes, whole: bool, separators: bytes, count: int) -> list[bytes]:
    """The first `count` fields of a text header, split at runs of `separators` as Mitsuba
    splits it; where `text` is not the whole file, a field it ends in may be cut short and
    is not one."""
    fields = re.split(b"[" + re.escape(separators) + b"]+", text.lstrip(separators))
    if not whole:
        fields = fields[:-1]
    if len(fields) < count:
        raise ValueError(f"its header does not hold {count} fields in its first {_TEXT_HEADER_BYTES} bytes")
    return fields[:count]


def _declared_count(field: bytes) -> int:
    match = _C_UNSIGNED.match(field)
    if match is None:
        raise ValueError(f"{field[:20]!r} is not a count")
    if match.group(1) == b"-":
        raise ValueError(f"{field[:20]!r} is negative, which Mitsuba takes for a count near 2**64")
    return int(match.group(2))


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image file as Mitsuba's Bitmap reads it, from its header
    alone, in the format its content says whatever its name; None where the content is no
    format Mitsuba reads (PNG, JPEG, OpenEXR, RGBE, PFM, binary PPM, BMP, TGA 2.0), which
    Mitsuba refuses to load. Raises ValueError naming the format for a header that declares
    no size, OSError where the file cannot be read."""
    with open(path, "rb") as handle:
        head = handle.read(_TEXT_HEADER_BYTES)
        whole = not handle.read(1)  # `head` is the whole file
        file_size = handle.seek(0, os.SEEK_END)
        handle.seek(max(file_size - len(_TGA_FOOTER), 0))
        footer = handle.read()
    image_format = _bitmap_format(head, footer)
    if image_format is None:
        return None
    try:
        if image_format == "BMP":  # int32 width and height at 18; Mitsuba takes the height's magnitude
            width, height = struct.unpack_from("<ii", head, 18)
            height = abs(height)
        elif image_format == "TGA":  # int16 width and height at 12, which Mitsuba casts to uint32
            width, height = (value & 0xFFFFFFFF for value in struct.unpack_from("<hh", head, 12))
        elif image_format == "PNG":  # libpng reads only a file whose first chunk is IHDR
            if head[12:16] != b"IHDR":
                raise ValueError("its first chunk is not IHDR")
            width, height = struct.unpack_from(">II", head, 16)
        elif image_format == "PPM":  # "P6", width, height, maxval, split at blanks and line ends only
            magic, width_field, height_field = _text_fields(head, whole, b" \t\n\r", 3)
            if magic != b"P6":
                raise ValueError(f"its first field is {magic[:20]!r}, not P6")
            width, height = _declared_count(width_field), _declared_count(height_field)
        elif image_format == "PFM":  # "PF" or "Pf" and any third byte, then width and height
            width_field, height_field = _text_fields(head[3:], whole, _C_WHITESPACE, 2)
            width, height = _declared_count(width_field), _declared_count(height_field)
        elif image_format == "RGBE":
            # After the "#?" line, the first line that splits at spaces and commas into
            # "-Y height +X width", wherever it stands (Mitsuba 3.9 keeps a line's '\r').
            lines = head.split(b"\n")[1:] if whole else head.split(b"\n")[1:-1]
            for line in lines:
                fields = [field for field in re.split(b"[ ,]", line) if field]
                if len(fields) == 4 and fields[0] == b"-Y" and fields[2] == b"+X":
                    width, height = _declared_count(fields[3]), _declared_count(fields[1])
                    break
            else:
                raise ValueError(f"no line '-Y height +X width' in its first {_TEXT_HEADER_BYTES} bytes")
        elif image_format == "OpenEXR":
            import OpenEXR

            try:
                with OpenEXR.File(str(path), header_only=True) as exr:
                    low, high = exr.header()["dataWindow"]
            except RuntimeError as error:  # how OpenEXR reports a broken file
                raise ValueError(str(error)) from None
            width, height = int(high[0] - low[0] + 1), int(high[1] - low[1] + 1)
        else:  # JPEG
            # The frame header's size, found by Pillow's walk through the markers, which is
            # libjpeg's (Pillow wants FF D8 FF where libjpeg takes FF D8: it refuses the rest).
            from PIL import Image

            try:
                with Image.open(path, formats=["JPEG"]) as image:  # lazy: the header only
                    width, height = image.size
            except Image.DecompressionBombError as error:  # Pillow's own bound, at twice its warning
                raise ValueError(str(error)) from None
    except (ValueError, OSError, IndexError, KeyError, struct.error) as error:
        raise ValueError(f"not a readable {image_format} image: {error}") from None
    if width < 0 or height < 0:
        raise ValueError(f"not a readable {image_format} image: it declares a size of {width}x{height}")
    return width, height


# Mitsuba's .serialized meshes (the `serialized` shape plugin's format, versions 3 and 4,
# the ones Mitsuba 3 reads): a u16 format id and a u16 version before each mesh, then the
# mesh as a zlib stream that opens with u32 flags, (version 4) a NUL-terminated name and
# u64 vertex and triangle counts; at the end of the file a table of the meshes' offsets
# (u64, version 3: u32) and a u32 mesh count. The stream compresses a thousandfold and
# Mitsuba allocates for the counts before it reads any data, so a few-KB file can declare
# gigabytes: the counts are read from the first bytes of the stream alone.
_SERIALIZED_FORMAT_ID = 0x041C
_SERIALIZED_VERSIONS = (3, 4)
_MESH_HAS_NORMALS, _MESH_HAS_UVS, _MESH_HAS_COLOURS, _MESH_DOUBLE_PRECISION = 0x0001, 0x0002, 0x0008, 0x2000
# Mitsuba takes a name of any length; one longer than this is no exporter's.
_MAX_MESH_NAME_BYTES = 4096


@dataclass(frozen=True)
class SerializedMeshHeader:
    """The counts and flags one mesh of a .serialized file declares."""

    vertices: int
    triangles: int
    flags: int

    @property
    def decoded_bytes(self) -> int:
        """What the mesh's stream inflates to by its header: per vertex a position and,
        as the flags say, a normal, a uv and a colour (which Mitsuba inflates and drops),
        in the file's precision, single unless it says double (Mitsuba converts to
        single once read); three u32 indices per triangle."""
        floats_per_vertex = (3 + 3 * bool(self.flags & _MESH_HAS_NORMALS) + 2 * bool(self.flags & _MESH_HAS_UVS)
                             + 3 * bool(self.flags & _MESH_HAS_COLOURS))
        float_bytes = 8 if self.flags & _MESH_DOUBLE_PRECISION else 4
        return self.vertices * floats_per_vertex * float_bytes + self.triangles * 3 * 4


def _inflate_head(handle: BinaryIO, size: int) -> bytes:
    """At most `size` bytes of the zlib stream that starts at the handle's position,
    inflating no more than that (fewer where the stream or the file ends first)."""
    inflater = zlib.decompressobj()
    head = b""
    while len(head) < size and not inflater.eof:
        compressed = inflater.unconsumed_tail or handle.read(1 << 16)
        if not compressed:
            break
        head += inflater.decompress(compressed, size - len(head))
    return head


def serialized_mesh_header(path: Path, shape_index: int = 0) -> SerializedMeshHeader:
    """The header of mesh `shape_index` of a .serialized file, found as Mitsuba finds it
    (mesh 0 right after the file's header, any other through the table at the end).
    Raises ValueError or OSError for a file Mitsuba could not read the mesh from."""
    with open(path, "rb") as handle:
        header = handle.read(4)
        if len(header) < 4:
            raise ValueError("the file ends inside its 4-byte header")
        format_id, version = struct.unpack("<HH", header)
        if format_id != _SERIALIZED_FORMAT_ID:
            raise ValueError(f"it starts with {format_id:#06x}, not the format id {_SERIALIZED_FORMAT_ID:#06x}")
        if version not in _SERIALIZED_VERSIONS:
            raise ValueError(f"it is format version {version}; Mitsuba reads versions 3 and 4")
        if shape_index:
            file_size = handle.seek(0, os.SEEK_END)
            offset_bytes = 8 if version == 4 else 4
            if file_size < 4 + 4:
                raise ValueError("the file ends before its mesh count")
            handle.seek(file_size - 4)
            (mesh_count,) = struct.unpack("<I", handle.read(4))
            if shape_index >= mesh_count:
                raise ValueError(f"shape_index {shape_index} is out of range: the file holds {mesh_count} meshes")
            entry_at = file_size - 4 - offset_bytes * (mesh_count - shape_index)
            if entry_at < 4:
                raise ValueError(f"its table of {mesh_count} mesh offsets is longer than the file")
            handle.seek(entry_at)
            (mesh_at,) = struct.unpack("<Q" if version == 4 else "<I", handle.read(offset_bytes))
            if mesh_at + 4 >= file_size:
                raise ValueError(f"the mesh's offset {mesh_at} is past the end of the file")
            handle.seek(mesh_at + 4)  # past the mesh's own format id and version, which Mitsuba skips unread
        name_bytes = _MAX_MESH_NAME_BYTES + 1 if version == 4 else 0
        try:
            head = _inflate_head(handle, 4 + name_bytes + 16)
        except zlib.error as error:
            raise ValueError(f"the mesh's zlib stream is corrupt: {error}") from None
    counts_at = 4
    if version == 4:
        name_end = head.find(b"\0", 4, 4 + name_bytes)
        if name_end < 0:
            raise ValueError(f"the mesh's name is longer than {_MAX_MESH_NAME_BYTES} bytes"
                             if len(head) >= 4 + name_bytes else "the mesh's stream ends inside its name")
        counts_at = name_end + 1
    if len(head) < counts_at + 16:
        raise ValueError("the mesh's stream ends before its vertex and triangle counts")
    (flags,) = struct.unpack_from("<I", head)
    vertices, triangles = struct.unpack_from("<QQ", head, counts_at)
    return SerializedMeshHeader(vertices=vertices, triangles=triangles, flags=flags)


# Tags of Mitsuba 3's scene format; a plugin tag's `type` must name a plugin of that kind.
PLUGIN_TAGS = {
    "shape": "Shape", "bsdf": "BSDF", "emitter": "Emitter", "sensor": "Sensor",
    "integrator": "Integrator", "texture": "Texture", "film": "Film",
    "rfilter": "ReconstructionFilter", "sampler": "Sampler", "medium": "Medium",
    "phase": "PhaseFunction", "volume": "Volume",
}
VALUE_TAGS = {
    "integer", "float", "boolean", "string", "vector", "point", "rgb", "spectrum",
    "transform", "translate", "rotate", "scale", "matrix", "lookat",
}
STRUCTURE_TAGS = {"scene", "include", "default", "ref", "alias"}
# Shapes whose shapes `scene.shapes()` does not list: the render stage's lobe and shape
# tables, indexed by the shapes it lists, would be read out of their range.
INSTANCING_SHAPES = {"shapegroup", "instance"}
KNOWN_TAGS = set(PLUGIN_TAGS) | VALUE_TAGS | STRUCTURE_TAGS

# A <string> whose value ends in one of these names a file, whatever its parameter name
# (plugins call theirs filename, but not all do).
FILE_SUFFIX = re.compile(
    r"\.(obj|ply|serialized|stl|mtl|exr|hdr|rgbe|pfm|png|jpe?g|bmp|tga|ppm|pgm|tiff?|vol|spd|csv|npy|npz|bin|raw"
    r"|xml|txt|gz|zip)$", re.IGNORECASE)
SUBSTITUTION = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")


class SceneError(ValueError):
    """A scene the farm will not load; the message names the file, line and attribute."""


@dataclass(frozen=True)
class SceneSource:
    """What a SCENE argument names: a checked XML file in its bundle, or a builtin."""

    xml_path: Path | None = None
    bundle_root: Path | None = None
    builtin_name: str | None = None

    @property
    def is_builtin(self) -> bool:
        return self.builtin_name is not None


@dataclass
class SceneDocument:
    """The flattened, checked scene: `root` is a `<scene>` element safe to hand to
    Mitsuba; `files` are the bundle files it references, each once, by the name the
    scene uses (inside the bundle; a link there is its name, not its target's, so
    that a copy made from `files` resolves as the original did)."""

    root: ET.Element
    xml_path: Path
    bundle_root: Path
    files: list[Path] = field(default_factory=list)
    _origins: dict[int, str] = field(default_factory=dict, repr=False)

    def origin(self, element: ET.Element) -> str:
        """'scene.xml line 12' for an element of the user's files, '' for one the
        loader added."""
        return self._origins.get(id(element), "")


# --- zip bundles --------------------------------------------------------------------


# What Python's zipfile decompresses; others (Deflate64, which Windows' Explorer writes
# for large files, PPMd, ...) fail only once an entry is read.
_READABLE_COMPRESSION = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate",
                         zipfile.ZIP_BZIP2: "bzip2", zipfile.ZIP_LZMA: "lzma"}
_ENCRYPTED_FLAG = 0x1  # bit 0 of the general-purpose flags (APPNOTE 4.4.4)


def _zip_entry_problem(info: zipfile.ZipInfo) -> str | None:
    name = info.filename
    if info.flag_bits & _ENCRYPTED_FLAG:
        return "is encrypted: a bundle takes no password, zip it without one"
    if info.compress_type not in _READABLE_COMPRESSION:
        return (f"uses compression method {info.compress_type}, which cannot be read here; zip it with one of "
                f"{', '.join(_READABLE_COMPRESSION.values())}")
    if "\x00" in name:
        return "has a NUL byte in its name"
    normalised = name.replace("\\", "/")
    if normalised.startswith("/") or re.match(r"^[A-Za-z]:", normalised):
        return "is an absolute path"
    if ".." in PurePosixPath(normalised).parts:
        return "contains '..'"
    mode = info.external_attr >> 16
    if stat.S_ISLNK(mode):
        return "is a symbolic link"
    # Many zip tools store permission bits only (file type 0): that is a plain file.
    if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
        return "is not a regular file or folder"
    return None


def extract_zip(zip_path: Path, dest: Path, *, max_total_bytes: int | None = None) -> Path:
    """Unpack a scene bundle into `dest` (missing or empty) and return its scene: the
    one .xml at its root, or of several there the one no other includes.

    Rejects entries that are absolute, contain `..`, are links or special files, or
    would land outside `dest`, and bundles whose uncompressed size exceeds
    `max_total_bytes` (default: the upload limit), counted while extracting so a
    lying header does not help."""
    zip_path, dest = Path(zip_path), Path(dest)
    limit = max_total_bytes if max_total_bytes is not None else get_settings().limits.upload_bytes
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise SceneError(f"cannot unpack {zip_path.name} into {dest}: it exists and is not an empty folder")
    try:
        archive = zipfile.ZipFile(zip_path)
    except (zipfile.BadZipFile, OSError) as error:
        raise SceneError(f"{zip_path.name} is not a readable zip file: {error}") from None
    with archive:
        entries = archive.infolist()
        if len(entries) > MAX_ZIP_ENTRIES:
            raise SceneError(f"{zip_path.name} has {len(entries)} entries, more than the limit of {MAX_ZIP_ENTRIES}")
        names = set()
        for info in entries:
            problem = _zip_entry_problem(info)
            if problem:
                raise SceneError(f"{zip_path.name}: entry {info.filename!r} {problem}")
            key = info.filename.replace("\\", "/").rstrip("/")
            if key in names:
                raise SceneError(f"{zip_path.name}: entry {info.filename!r} appears twice")
            names.add(key)
        if sum(info.file_size for info in entries) > limit:
            raise SceneError(f"{zip_path.name} unpacks to more than the limit of {limit} bytes")
        if not any("/" not in n and n.lower().endswith(".xml") for n in names):
            nested = sorted(n for n in names if n.lower().endswith(".xml") and "/" in n)
            hint = f" (.xml in subfolders: {nested[:5]})" if nested else ""
            raise SceneError(f"{zip_path.name} must hold the scene's .xml at its root; found none{hint}")

        dest.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
        try:
            staging_real = staging.resolve()
            written = 0
            for info in entries:
                target = (staging / info.filename.replace("\\", "/")).resolve()
                if staging_real not in target.parents and target != staging_real:
                    raise SceneError(f"{zip_path.name}: entry {info.filename!r} escapes the bundle")
                if info.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with archive.open(info) as source, open(target, "xb") as sink:
                    while chunk := source.read(1 << 20):
                        written += len(chunk)
                        if written > limit:
                            raise SceneError(f"{zip_path.name} unpacks to more than the limit of {limit} bytes")
                        sink.write(chunk)
            scene_xml = find_scene_xml(staging, zip_path.name).name
            if dest.exists():
                dest.rmdir()
            os.rename(staging, dest)
        except zipfile.BadZipFile as error:  # a CRC or header error found while reading
            shutil.rmtree(staging, ignore_errors=True)
            raise SceneError(f"{zip_path.name} is corrupt: {error}") from None
        except OSError as error:  # e.g. an entry both a file and a folder
            shutil.rmtree(staging, ignore_errors=True)
            raise SceneError(f"{zip_path.name}: cannot unpack {error.filename and Path(error.filename).name!r}: "
                             f"{error.strerror}") from None
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return dest / scene_xml


def find_scene_xml(bundle: Path, label: str | None = None) -> Path:
    """The scene file of a bundle folder: the one .xml at its root (the suffix in any
    case), or of several there the one that no .xml of the bundle includes (the others
    are its includes, as `pathfarm submit` packs a scene whose includes lie beside it).
    An include whose name uses a `$parameter` or leaves the bundle names nothing here;
    `check_references` judges it later. `label` names the bundle in errors."""
    bundle = Path(bundle)
    label = label or str(bundle)
    root_xmls = sorted(p.name for p in bundle.glob("*") if p.suffix.lower() == ".xml" and p.is_file())
    if len(root_xmls) == 1:
        return bundle / root_xmls[0]
    if not root_xmls:
        raise SceneError(f"{label} must hold the scene's .xml at its root; found none")
    real_root = Path(os.path.realpath(bundle))
    roots = [Path(os.path.realpath(real_root / n)) for n in root_xmls]
    # Only what a root .xml reaches counts: a variant in a subfolder that includes the
    # scene made the scene itself look like an include. Bounded as loading is.
    included: set[Path] = set()
    to_read, read = list(roots), set()
    while to_read and len(read) < MAX_INCLUDE_LOADS:
        xml = to_read.pop()
        if xml in read:
            continue
        read.add(xml)
        try:
            tree = _parse_with_lines(xml, xml.name, {})
        except SceneError:
            continue  # malformed: it includes nothing, and stays a candidate if at the root
        for element in tree.iter("include"):
            name = element.get("filename", "").replace("\\", "/")
            if not name or "$" in name or name.startswith("/") or ".." in PurePosixPath(name).parts:
                continue
            for candidate in (xml.parent / name, real_root / name):
                if candidate.is_file():
                    target = Path(os.path.realpath(candidate))
                    if target.is_relative_to(real_root):  # check_references names one outside
                        included.add(target)
                        to_read.append(target)
                    break
    scenes = [n for n, real in zip(root_xmls, roots) if real not in included]
    if len(scenes) != 1:
        which = (f"{', '.join(scenes)} are each included by no other" if scenes
                 else "each is included by another (a cycle)")
        raise SceneError(f"{label} holds {len(root_xmls)} .xml files at its root ({', '.join(root_xmls)}) and "
                         f"{which}; the scene must be the one .xml at the root that the others do not include "
                         "(an include named with a $parameter is not followed here: name it plainly, or put "
                         "the included file in a subfolder)")
    return bundle / scenes[0]


# --- XML parsing with source lines ---------------------------------------------------


def _parse_with_lines(path: Path, label: str, origins: dict[int, str]) -> ET.Element:
    """Parse one XML file into an ElementTree, remembering each element's line.

    DOCTYPE and entity declarations are refused: Mitsuba's format has none, and they
    are the way to entity-expansion bombs and external entity reads."""
    parser = xml.parsers.expat.ParserCreate()
    stack: list[ET.Element] = []
    roots: list[ET.Element] = []

    def start(tag, attributes):
        if len(stack) >= MAX_ELEMENT_DEPTH:
            raise SceneError(f"{label} line {parser.CurrentLineNumber}: elements nest deeper than "
                             f"{MAX_ELEMENT_DEPTH}")
        element = ET.Element(tag, attributes)
        origins[id(element)] = f"{label} line {parser.CurrentLineNumber}"
        (stack[-1].append(element) if stack else roots.append(element))
        stack.append(element)

    def end(tag):
        stack.pop()

    def refuse_doctype(*_):
        raise SceneError(f"{label} line {parser.CurrentLineNumber}: DOCTYPE/ENTITY declarations are not allowed in scene files")

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.StartDoctypeDeclHandler = refuse_doctype
    parser.EntityDeclHandler = refuse_doctype
    try:
        data = path.read_bytes()
    except OSError as error:
        raise SceneError(f"cannot read {label}: {error.strerror}") from None
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as error:
        raise SceneError(f"{label} is not well-formed XML: {xml.parsers.expat.errors.messages[error.code]} "
                         f"at line {error.lineno}, column {error.offset + 1}") from None
    root = roots[0]
    if root.tag != "scene":
        raise SceneError(f"{label} line 1: the root element is <{root.tag}>, expected <scene>")
    return root


# --- reference checks ---------------------------------------------------------------


class _Checker:
    def __init__(self, bundle_root: Path):
        self.bundle_root = Path(os.path.realpath(bundle_root))
        self.origins: dict[int, str] = {}
        self.files: dict[Path, None] = {}  # an ordered set: a texture used twice is one file
        self._plugin_manager = None
        self.loads = 0
        self.elements = 0
        self.xml_bytes = 0
        self.image_pixels = 0
        self.mesh_bytes = 0

    def label(self, path: Path) -> str:
        try:
            return str(Path(os.path.realpath(path)).relative_to(self.bundle_root))
        except ValueError:
            return path.name

    def where(self, element: ET.Element) -> str:
        return self.origins.get(id(element), "scene")

    def resolve(self, value: str, base_dir: Path, element: ET.Element, attribute: str) -> Path:
        """The checked real path a reference names (recorded in `files` by its name in
        the bundle), or a SceneError saying why not."""
        where = f"{self.where(element)}, <{element.tag}> {attribute}={value!r}"
        if not value or "\x00" in value:
            raise SceneError(f"{where}: empty or invalid file name")
        posix = value.replace("\\", "/")
        if posix.startswith("/") or re.match(r"^[A-Za-z]:", posix) or posix.startswith("~"):
            raise SceneError(f"{where}: absolute paths are not allowed; name files relative to the bundle")
        if ".." in PurePosixPath(posix).parts:
            raise SceneError(f"{where}: '..' is not allowed; the scene may only use files inside its bundle")
        candidates = [base_dir / posix]
        if base_dir != self.bundle_root:
            candidates.append(self.bundle_root / posix)
        for candidate in candidates:
            if not os.path.lexists(candidate):
                continue
            real = Path(os.path.realpath(candidate))
            if self.bundle_root not in real.parents:
                raise SceneError(f"{where}: a symbolic link leads outside the bundle")
            if not real.is_file():
                raise SceneError(f"{where}: not a regular file")
            self.files[Path(os.path.normpath(candidate))] = None
            return real
        raise SceneError(f"{where}: file not found in the bundle")

    def count_images(self, root: ET.Element) -> None:
        """Add the pixels of the image that each plugin of the flattened scene that loads a
        Bitmap from its filename (BITMAP_PLUGINS) declares to the scene's, which must stay
        within PATHFARM_LIMIT_IMAGE_PIXELS; refuse such a plugin whose file is no image
        Mitsuba reads, or that names none (a bitmap texture without a filename crashes
        Mitsuba 3.9, and the API process with it).

        Every plugin's image counts, a file named twice twice: loading with optimize=False,
        as the loader does, Mitsuba decodes the file once for each plugin that names it (only
        a <ref> shares one), and holds all of them, so that ten thousand small PNGs of zeros,
        or one named ten thousand times, are as large as one huge one."""
        limit = get_settings().limits.image_pixels
        for plugin in root.iter():
            if (plugin.tag, plugin.get("type")) not in BITMAP_PLUGINS:
                continue
            filenames = plugin.findall("string[@name='filename']")
            if not filenames:
                raise SceneError(f"{self.where(plugin)}: <{plugin.tag} type={plugin.get('type')!r}> names no image: "
                                 f"give it one with <string name=\"filename\" value=\"...\"/>")
            for filename in filenames:
                path = Path(filename.get("value"))  # the checked real path
                where = f"{self.where(filename)}, {self.label(path)!r}"
                try:
                    size = image_size(path)
                except OSError as error:
                    raise SceneError(f"{where}: cannot read it: {error.strerror}") from None
                except ValueError as error:
                    raise SceneError(f"{where}: {error}") from None
                if size is None:
                    raise SceneError(f"{where}: not an image Mitsuba reads, whatever its name: <{plugin.tag} "
                                     f"type={plugin.get('type')!r}> loads it as PNG, JPEG, OpenEXR, RGBE (.hdr), PFM, "
                                     f"binary PPM (P6), BMP or TGA 2.0, told by its content, and it is none of them")
                self.image_pixels += size[0] * size[1]
                if self.image_pixels > limit:
                    raise SceneError(f"{where}: the image is {size[0]}x{size[1]}, {size[0] * size[1]:,} pixels, which "
                                     f"makes the scene's images {self.image_pixels:,} pixels in all, over the limit "
                                     f"of {limit:,} (PATHFARM_LIMIT_IMAGE_PIXELS): Mitsuba decodes every image in "
                                     f"full")

    def count_serialized_meshes(self, root: ET.Element) -> None:
        """Add the size each <shape type="serialized"> of the flattened scene declares for
        its mesh to the scene's, which must stay within PATHFARM_LIMIT_MESH_BYTES.

        Counted once the scene is flattened, its $parameters substituted and its files
        checked, since a shape's shape_index may follow its filename. Only the mesh the
        shape names is counted, which is the one Mitsuba reads (it refuses a shape_index
        given twice or as other than an <integer>), whatever the file's suffix; once for
        each shape that names it, since Mitsuba loads a mesh for every shape, as it
        decodes an image for every plugin (count_images)."""
        limit = get_settings().limits.mesh_bytes
        for shape in root.iter("shape"):
            if shape.get("type") != "serialized":
                continue
            index_element = shape.find("integer[@name='shape_index']")
            shape_index = 0
            if index_element is not None:
                value = index_element.get("value", "")
                # as Mitsuba parses an integer (blanks, a minus, digits); past 18 digits it is out of its range anyway
                shape_index = int(value) if re.fullmatch(r"\s*-?[0-9]{1,18}\s*", value) else -1
                if shape_index < 0:
                    raise SceneError(f"{self.where(index_element)}: shape_index={value!r} is not a mesh index "
                                     f"(an integer from 0)")
            for filename in shape.findall("string[@name='filename']"):
                path = Path(filename.get("value"))  # the checked real path
                where = f"{self.where(filename)}, {self.label(path)!r} mesh {shape_index}"
                try:
                    mesh = serialized_mesh_header(path, shape_index)
                except (ValueError, OSError) as error:
                    raise SceneError(f"{where}: not a readable .serialized mesh: {error}") from None
                self.mesh_bytes += mesh.decoded_bytes
                if self.mesh_bytes > limit:
                    raise SceneError(f"{where}: the mesh declares {mesh.vertices:,} vertices and {mesh.triangles:,} "
                                     f"triangles, {mesh.decoded_bytes:,} bytes decoded, which makes the scene's "
                                     f".serialized meshes {self.mesh_bytes:,} bytes in all, over the limit of "
                                     f"{limit:,} (PATHFARM_LIMIT_MESH_BYTES): Mitsuba allocates each mesh for its "
                                     f"counts before it reads the data")

    def check_plugin(self, element: ET.Element) -> None:
        if element.tag == "path":
            raise SceneError(f"{self.where(element)}: <path> (an extra search folder) is not allowed; "
                             f"files are found relative to the scene file and its bundle")
        if element.tag not in KNOWN_TAGS:
            raise SceneError(f"{self.where(element)}: unknown element <{element.tag}>")
        if element.tag == "medium":
            raise SceneError(f"{self.where(element)}: <medium> (a participating medium) is not supported: pathfarm's "
                             f"path tracer follows light between surfaces only and would render the scene without "
                             f"it; remove the medium (and the shapes' interior/exterior references to it)")
        kind = PLUGIN_TAGS.get(element.tag)
        if kind is None or "type" not in element.attrib:
            return
        if self._plugin_manager is None:
            from services.mitsuba_env import mitsuba

            self._plugin_manager = mitsuba().PluginManager.instance()
        plugin = element.attrib["type"]
        if element.tag == "shape" and plugin in INSTANCING_SHAPES:
            raise SceneError(f"{self.where(element)}: <shape type={plugin!r}> (instancing) is not supported: the "
                             f"light-path components and the motion vectors classify and move each shape of the "
                             f"scene's top level, and a shape group's shapes are not among them; give each "
                             f"instance as a shape of its own")
        found = self._plugin_manager.plugin_type(plugin).name
        if found == "Unknown":
            raise SceneError(f"{self.where(element)}: unknown {element.tag} plugin type {plugin!r}")
        if found != kind:
            raise SceneError(f"{self.where(element)}: {plugin!r} is a {found} plugin, not a {element.tag}")

    def substitute(self, element: ET.Element, defaults: dict[str, str]) -> None:
        for attribute, value in element.attrib.items():
            if "$" not in value:
                continue

            def replace(match, attribute=attribute):
                name = match.group(1)
                if name not in defaults:
                    raise SceneError(f"{self.where(element)}: {attribute}={element.attrib[attribute]!r} uses ${name}, "
                                     f"which no <default name={name!r}> defines")
                return defaults[name]

            element.set(attribute, SUBSTITUTION.sub(replace, value))

    def load(self, path: Path, depth: int, defaults: dict[str, str]) -> ET.Element:
        """Parse `path`, inline its includes and check every reference, recursively."""
        if depth > MAX_INCLUDE_DEPTH:
            raise SceneError(f"{self.label(path)}: includes nest deeper than {MAX_INCLUDE_DEPTH} (a cycle?)")
        self.loads += 1
        if self.loads > MAX_INCLUDE_LOADS:
            raise SceneError(f"{self.label(path)}: the scene includes files more than {MAX_INCLUDE_LOADS} times in all")
        self.xml_bytes += path.stat().st_size
        if self.xml_bytes > MAX_SCENE_XML_BYTES:
            raise SceneError(f"{self.label(path)}: the scene's XML with its includes (each time it is included) is "
                             f"more than {MAX_SCENE_XML_BYTES:,} bytes")
        root = _parse_with_lines(path, self.label(path), self.origins)
        self.elements += sum(1 for _ in root.iter())
        if self.elements > MAX_SCENE_ELEMENTS:
            raise SceneError(f"{self.label(path)}: the scene has more than {MAX_SCENE_ELEMENTS} elements with its includes")
        for element in root.findall("default"):
            name, value = element.get("name"), element.get("value")
            if not name or value is None:
                raise SceneError(f"{self.where(element)}: <default> needs name and value")
            defaults.setdefault(name, value)
            root.remove(element)
        base_dir = Path(os.path.realpath(path)).parent
        parents = {child: parent for parent in root.iter() for child in parent}
        # This file's own elements in document order, as Mitsuba reads them: a
        # <default> that an include defines serves what comes after the include. The
        # elements an include brings are its own load's, substituted and checked there.
        for element in list(root.iter()):
            self.substitute(element, defaults)
            self.check_plugin(element)
            if element.tag == "include":
                self._inline(element, parents[element], base_dir, depth, defaults, root.get("version"))
            else:
                self._check_references(element, base_dir)
        return root

    def _check_references(self, element: ET.Element, base_dir: Path) -> None:
        if "filename" in element.attrib:
            real = self.resolve(element.attrib["filename"], base_dir, element, "filename")
            element.set("filename", str(real))
        if element.tag == "string" and self._names_file(element):
            real = self.resolve(element.get("value", ""), base_dir, element, f"{element.get('name')!r} value")
            element.set("value", str(real))

    @staticmethod
    def _names_file(element: ET.Element) -> bool:
        name, value = element.get("name", ""), element.get("value", "")
        return "filename" in name or "/" in value or "\\" in value or bool(FILE_SUFFIX.search(value))

    def _inline(self, include: ET.Element, parent: ET.Element, base_dir: Path, depth: int, defaults: dict[str, str],
                version: str | None) -> None:
        path = self.resolve(include.get("filename", ""), base_dir, include, "filename")
        included = self.load(path, depth + 1, defaults)
        other = included.get("version")
        if version and other and other.split(".")[0] != version.split(".")[0]:
            raise SceneError(f"{self.where(include)}: included {self.label(path)} has scene version {other}, "
                             f"the including file {version}; convert it to the same version")
        index = list(parent).index(include)
        parent.remove(include)
        for offset, child in enumerate(list(included)):
            parent.insert(index + offset, child)


def _depth(root: ET.Element) -> int:
    """How deep elements nest below and including `root` (iteratively: the tree may be
    deeper than Python's recursion allows)."""
    deepest, pending = 0, [(root, 1)]
    while pending:
        element, depth = pending.pop()
        deepest = max(deepest, depth)
        pending.extend((child, depth + 1) for child in element)
    return deepest


def check_references(xml_path: Path, bundle_root: Path | None = None) -> SceneDocument:
    """Parse the scene at `xml_path`, follow its includes, and check that every file it
    names is a regular file inside `bundle_root` (default: the XML's folder).

    Raises SceneError naming the file, line and attribute of the first problem:
    malformed XML, an unknown element or plugin type, an absolute path, `..`, a link
    leaving the bundle, a missing file, an undefined `$parameter`, a bitmap texture or
    envmap whose file is no image Mitsuba reads, images or .serialized meshes whose
    headers declare more than their limit."""
    xml_path = Path(xml_path)
    bundle_root = Path(bundle_root) if bundle_root is not None else xml_path.parent
    if not bundle_root.is_dir():
        raise SceneError(f"scene bundle folder {bundle_root} does not exist")
    checker = _Checker(bundle_root)
    real_xml = Path(os.path.realpath(xml_path))
    if checker.bundle_root not in real_xml.parents:
        raise SceneError(f"scene file {xml_path} is not inside its bundle {bundle_root}")
    if not real_xml.is_file():
        raise SceneError(f"scene file {xml_path} does not exist")
    root = checker.load(real_xml, depth=0, defaults={})
    if _depth(root) > MAX_ELEMENT_DEPTH:
        raise SceneError(f"{checker.label(real_xml)}: with its includes inlined, elements nest deeper than "
                         f"{MAX_ELEMENT_DEPTH}")
    checker.count_images(root)
    checker.count_serialized_meshes(root)
    return SceneDocument(root=root, xml_path=real_xml, bundle_root=checker.bundle_root,
                         files=list(checker.files), _origins=checker.origins)


def resolve_scene(scene: str | os.PathLike, *, unpack_dir: Path | None = None) -> SceneSource:
    """Turn a SCENE argument into a SceneSource. A .zip is unpacked into `unpack_dir`
    (default: a fresh temporary folder) and its root .xml becomes the scene."""
    text = os.fspath(scene)
    if text.startswith(BUILTIN_PREFIX):
        from services.scene.builtin import builtin_names

        name = text[len(BUILTIN_PREFIX):]
        if name not in builtin_names():
            raise SceneError(f"unknown built-in scene {text!r}; built-ins: {', '.join(BUILTIN_PREFIX + n for n in builtin_names())}")
        return SceneSource(builtin_name=name)
    path = Path(text)
    if not path.exists():
        raise SceneError(f"scene {text!r} does not exist (expected an .xml file, a .zip bundle or builtin:NAME)")
    suffix = path.suffix.lower()
    if suffix == ".zip":
        dest = Path(unpack_dir) if unpack_dir is not None else Path(tempfile.mkdtemp(prefix="pathfarm-bundle-")) / "bundle"
        xml_path = extract_zip(path, dest)
        return SceneSource(xml_path=xml_path, bundle_root=dest)
    if suffix == ".xml":
        return SceneSource(xml_path=path, bundle_root=path.parent)
    raise SceneError(f"scene {text!r} is neither an .xml file, a .zip bundle nor builtin:NAME")
