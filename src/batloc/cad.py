"""STEP and IGES CAD as integrators receive it: read the exact B-rep and tessellate it into mm.

Needs the optional extra ``batloc[cad]`` (OCP, the Python bindings of Open CASCADE, from the
``cadquery-ocp`` wheel). Without it, :func:`read_cad` raises an :class:`~batloc.errors.InputError`
that names the extra to install.

- **Units.** STEP and IGES files declare their length unit; OCCT's readers convert to the unit
  of the process-wide ``xstep.cascade.unit`` setting, which :func:`read_shape` sets to ``MM``
  for the read (and restores afterwards). A file written in metres comes out in mm.
- **Tessellation.** ``BRepMesh_IncrementalMesh`` with an absolute chordal tolerance (the largest
  distance allowed between a triangle and the exact surface) and an angular tolerance (the
  largest angle between the normals at a triangle's corners). The defaults
  (:data:`DEFAULT_CHORDAL_TOLERANCE_MM`, :data:`DEFAULT_ANGULAR_TOLERANCE_DEG`) are measured
  against the exact surface in ``docs/cad.md`` (:func:`surface_deviation` does the measuring).
- **Quiet.** OCCT's message printers are detached while it reads and meshes (library code
  never prints) and put back afterwards.
- **Orientation.** Each face's triangles are wound by the face's orientation in its solid
  (``TopAbs_REVERSED`` faces, and mirroring placements, flip the winding), so the normals of a
  solid point outward. Faces that come without a shell (IGES trimmed surfaces, loose STEP faces)
  are sewn first, and each closed shell that results is made a solid oriented outward.
- **Assemblies.** Every solid, shell and face of the file, with its placement, is merged into
  one mesh; the vertices that faces share along their edges are welded, so a closed solid gives
  a watertight mesh.

OCCT keeps global state (the unit setting, its message printers): do not call these functions
from several threads at once.
"""
from __future__ import annotations

import math
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["CAD_SUFFIXES", "DEFAULT_CHORDAL_TOLERANCE_MM", "DEFAULT_ANGULAR_TOLERANCE_DEG", "read_cad",
           "read_shape", "tessellate", "surface_deviation"]

#: File suffixes read by :func:`read_cad` (lower case).
CAD_SUFFIXES = (".step", ".stp", ".iges", ".igs")
#: Default chordal tolerance, mm: measured maximum distance of the triangles to the exact surface
#: (docs/cad.md); well below the reference's 1 mm sample spacing and a scanner's noise.
DEFAULT_CHORDAL_TOLERANCE_MM = 0.05
#: Default angular tolerance, degrees: bounds the triangles on small radii (fillets, thin pins).
DEFAULT_ANGULAR_TOLERANCE_DEG = 20.0

_EXTRA_HINT = "reading STEP/IGES needs the optional extra: pip install 'batloc[cad]'"
_STEP = (".step", ".stp")
#: Sewing tolerance for faces that come without a shell, mm (gaps between their edges).
_SEW_TOLERANCE_MM = 1e-2
#: Vertices of different faces closer than this are one vertex, mm.
_WELD_TOLERANCE_MM = 1e-6


def _ocp(path: Path):
    """Import OCP or raise the InputError that names the extra."""
    try:
        import OCP  # noqa: F401  (the package first: a blocked or missing OCP fails here)
        from OCP import (
            BRep,
            BRepBuilderAPI,
            BRepLib,
            BRepMesh,
            BRepTools,
            GeomAPI,
            IFSelect,
            IGESControl,
            Interface,
            Message,
            STEPControl,
            TopAbs,
            TopExp,
            TopLoc,
            TopoDS,
            gp,
        )
    except ImportError:
        raise InputError(path, _EXTRA_HINT) from None
    return {"BRep": BRep, "BRepBuilderAPI": BRepBuilderAPI, "BRepLib": BRepLib, "BRepMesh": BRepMesh,
            "BRepTools": BRepTools, "GeomAPI": GeomAPI, "IFSelect": IFSelect, "IGESControl": IGESControl,
            "Interface": Interface, "Message": Message, "STEPControl": STEPControl, "TopAbs": TopAbs,
            "TopExp": TopExp, "TopLoc": TopLoc, "TopoDS": TopoDS, "gp": gp}


def _static(cls, name: str):
    """A static method of an OCP class: ``name_s`` in OCP 7.x, plain ``name`` in some 8.x classes."""
    return getattr(cls, name + "_s", None) or getattr(cls, name)


@contextmanager
def _quiet(m):
    """Detach OCCT's message printers for the block (library code never prints), then put them back."""
    messenger = _static(m["Message"].Message, "DefaultMessenger")()
    printers = list(messenger.Printers())
    for p in printers:
        messenger.RemovePrinter(p)
    try:
        yield
    finally:
        for p in printers:
            messenger.AddPrinter(p)


def _check_cad_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in CAD_SUFFIXES:
        raise InputError(path, f"unsupported CAD format {path.suffix!r}; use one of {', '.join(CAD_SUFFIXES)}")
    if not path.exists():
        raise InputError(path, "CAD file does not exist")
    if path.is_dir():
        raise InputError(path, "is a folder, expected a CAD file")
    if path.stat().st_size == 0:
        raise InputError(path, "CAD file is empty")
    return path


def _explore(m, shape, kind: str, avoid: str | None = None):
    TopAbs, TopExp = m["TopAbs"], m["TopExp"]
    args = (shape, getattr(TopAbs, f"TopAbs_{kind}"))
    if avoid is not None:
        args += (getattr(TopAbs, f"TopAbs_{avoid}"),)
    ex = TopExp.TopExp_Explorer(*args)
    while ex.More():
        yield ex.Current()
        ex.Next()


def _sew_loose_faces(m, path: Path, shape):
    """Sew the faces that belong to no shell; closed shells become outward-oriented solids."""
    loose = list(_explore(m, shape, "FACE", avoid="SHELL"))
    if not loose:
        return shape
    BRepBuilderAPI, BRepLib, TopoDS = m["BRepBuilderAPI"], m["BRepLib"], m["TopoDS"]
    sewing = BRepBuilderAPI.BRepBuilderAPI_Sewing(_SEW_TOLERANCE_MM)
    for s in _explore(m, shape, "SHELL"):
        sewing.Add(s)
    for f in loose:
        sewing.Add(f)
    sewing.Perform()
    sewn = sewing.SewedShape()
    if sewn.IsNull():
        raise InputError(path, "its faces could not be sewn into a surface")
    builder = TopoDS.TopoDS_Builder()
    out = TopoDS.TopoDS_Compound()
    builder.MakeCompound(out)
    shell_cast = _static(TopoDS.TopoDS, "Shell")
    is_closed = _static(m["BRep"].BRep_Tool, "IsClosed")
    for s in _explore(m, sewn, "SHELL"):
        shell = shell_cast(s)
        if is_closed(shell):
            solid = BRepBuilderAPI.BRepBuilderAPI_MakeSolid(shell).Solid()
            _static(BRepLib.BRepLib, "OrientClosedSolid")(solid)
            builder.Add(out, solid)
        else:
            builder.Add(out, shell)
    for f in _explore(m, sewn, "FACE", avoid="SHELL"):
        builder.Add(out, f)
    return out


def read_shape(path: str | Path):
    """Read a STEP or IGES file into one OCCT shape, in mm.

    Parameters
    ----------
    path : str or Path
        ``.step``/``.stp`` or ``.iges``/``.igs`` (suffix case does not matter).

    Returns
    -------
    OCP.TopoDS.TopoDS_Shape
        Every root of the file (an assembly's parts at their placements), lengths in mm. Faces
        without a shell are sewn (see the module's notes).

    Raises
    ------
    InputError
        Without OCP (naming the extra ``batloc[cad]``); when the file is missing, empty, not a
        readable STEP/IGES file, or holds no surface.
    """
    path = _check_cad_path(path)
    m = _ocp(path)
    with _quiet(m):
        return _read_shape(m, path)


def _read_shape(m, path: Path):
    is_step = path.suffix.lower() in _STEP
    fmt = "STEP" if is_step else "IGES"
    reader = m["STEPControl"].STEPControl_Reader() if is_step else m["IGESControl"].IGESControl_Reader()
    static = m["Interface"].Interface_Static  # the reader's creation registers the settings
    before = _static(static, "CVal")("xstep.cascade.unit")
    _static(static, "SetCVal")("xstep.cascade.unit", "MM")
    try:
        status = reader.ReadFile(str(path))
        if status != m["IFSelect"].IFSelect_ReturnStatus.IFSelect_RetDone:
            raise InputError(path, f"is not a readable {fmt} file (the reader says {status.name})")
        n_roots = reader.TransferRoots()
    finally:
        if before:
            _static(static, "SetCVal")("xstep.cascade.unit", before)
    if n_roots == 0:
        raise InputError(path, f"the {fmt} file holds no shape that can be read")
    shape = reader.OneShape()
    if shape.IsNull() or next(_explore(m, shape, "FACE"), None) is None:
        raise InputError(path, f"the {fmt} file holds no surface (no faces to tessellate)")
    return _sew_loose_faces(m, path, shape)


def _face_meshes(m, shape):
    """Per face: (face, nodes (k, 3) mm in the shape's frame, triangles (t, 3) 0-based, outward winding)."""
    BRep_Tool, TopAbs, TopLoc, TopoDS = m["BRep"].BRep_Tool, m["TopAbs"], m["TopLoc"], m["TopoDS"]
    face_cast = _static(TopoDS.TopoDS, "Face")
    triangulation = _static(BRep_Tool, "Triangulation")
    for s in _explore(m, shape, "FACE"):
        face = face_cast(s)
        loc = TopLoc.TopLoc_Location()
        tri = triangulation(face, loc)
        if tri is None or tri.NbTriangles() == 0:
            yield face, None, None
            continue
        nodes = np.array([tri.Node(i).Coord() for i in range(1, tri.NbNodes() + 1)], dtype=np.float64)
        tris = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], dtype=np.int64) - 1
        flip = face.Orientation() == TopAbs.TopAbs_Orientation.TopAbs_REVERSED
        if not loc.IsIdentity():
            trsf = loc.Transformation()
            M = np.array([[trsf.Value(r, c) for c in range(1, 5)] for r in range(1, 4)])
            nodes = nodes @ M[:, :3].T + M[:, 3]
            flip ^= bool(trsf.IsNegative())
        if flip:
            tris = tris[:, [0, 2, 1]]
        yield face, nodes, tris


def _mesh(m, shape, chordal_tolerance_mm: float, angular_tolerance_deg: float) -> None:
    if not (chordal_tolerance_mm > 0 and math.isfinite(chordal_tolerance_mm)):
        raise InputError(None, f"chordal_tolerance_mm must be > 0, got {chordal_tolerance_mm}")
    if not (0 < angular_tolerance_deg < 180):
        raise InputError(None, f"angular_tolerance_deg must be in (0, 180), got {angular_tolerance_deg}")
    _static(m["BRepTools"].BRepTools, "Clean")(shape)  # a finer or coarser earlier mesh would be kept
    m["BRepMesh"].BRepMesh_IncrementalMesh(shape, float(chordal_tolerance_mm), False,
                                           math.radians(angular_tolerance_deg), True)


def _weld(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than the weld tolerance; drop triangles that collapse."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(V).query_pairs(_WELD_TOLERANCE_MM, output_type="ndarray")
    n = len(V)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    n_groups, label = connected_components(graph, directed=False)
    first = np.full(n_groups, n, dtype=np.int64)
    np.minimum.at(first, label, np.arange(n))  # each group keeps its first vertex (stable order)
    order = np.argsort(first)
    new_id = np.empty(n_groups, dtype=np.int64)
    new_id[order] = np.arange(n_groups)
    Fw = new_id[label[F]]
    keep = (Fw[:, 0] != Fw[:, 1]) & (Fw[:, 1] != Fw[:, 2]) & (Fw[:, 0] != Fw[:, 2])
    return V[first[order]], Fw[keep]


def tessellate(shape, chordal_tolerance_mm: float = DEFAULT_CHORDAL_TOLERANCE_MM,
               angular_tolerance_deg: float = DEFAULT_ANGULAR_TOLERANCE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate an OCCT shape into one welded mesh.

    Parameters
    ----------
    shape : OCP.TopoDS.TopoDS_Shape
        As :func:`read_shape` returns it (lengths in mm). Its faces' triangulations are replaced.
    chordal_tolerance_mm : float
        Largest distance between a triangle and the exact surface, mm (absolute, not relative).
    angular_tolerance_deg : float
        Largest angle between the surface normals at a triangle's corners, degrees.

    Returns
    -------
    vertices : ndarray, shape (n, 3), float64, mm
    triangles : ndarray, shape (m, 3), int64
        Wound so that the normals of solids point outward.

    Raises
    ------
    InputError
        When the tolerances are not positive, or no face could be triangulated.
    """
    m = _ocp(None)
    with _quiet(m):
        _mesh(m, shape, chordal_tolerance_mm, angular_tolerance_deg)
        faces = list(_face_meshes(m, shape))
    Vs, Fs, base = [], [], 0
    for _, nodes, tris in faces:
        if nodes is None:
            continue
        Vs.append(nodes)
        Fs.append(tris + base)
        base += len(nodes)
    if not Fs:
        raise InputError(None, "no face of the CAD shape could be triangulated")
    return _weld(np.concatenate(Vs), np.concatenate(Fs))


def read_cad(path: str | Path, chordal_tolerance_mm: float = DEFAULT_CHORDAL_TOLERANCE_MM,
             angular_tolerance_deg: float = DEFAULT_ANGULAR_TOLERANCE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Read a STEP or IGES file as a triangle mesh in mm.

    Parameters
    ----------
    path : str or Path
        ``.step``, ``.stp``, ``.iges`` or ``.igs``; in any declared length unit.
    chordal_tolerance_mm : float
        Largest distance between a triangle and the exact surface, mm.
    angular_tolerance_deg : float
        Largest angle between the surface normals at a triangle's corners, degrees.

    Returns
    -------
    vertices : ndarray, shape (n, 3), float64, mm
        In the file's own frame (an assembly's parts at their placements).
    triangles : ndarray, shape (m, 3), int64
        Consistent with the faces' orientation: outward normals for solids; a closed solid is
        watertight.

    Raises
    ------
    InputError
        Without OCP installed (``pip install 'batloc[cad]'``); for a missing, empty or unreadable
        file, or one with no surface to tessellate.
    """
    path = Path(path)
    shape = read_shape(path)
    try:
        return tessellate(shape, chordal_tolerance_mm, angular_tolerance_deg)
    except InputError as e:
        if e.path is not None:
            raise
        raise InputError(path, e.problem) from None


def surface_deviation(shape, chordal_tolerance_mm: float = DEFAULT_CHORDAL_TOLERANCE_MM,
                      angular_tolerance_deg: float = DEFAULT_ANGULAR_TOLERANCE_DEG, *,
                      curved_only: bool = False) -> dict:
    """Measure a tessellation against the exact surface it approximates.

    Tessellates ``shape`` as :func:`tessellate` does and projects, face by face, each triangle's
    vertices, centroid and edge midpoints onto the face's exact surface
    (``GeomAPI_ProjectPointOnSurf``).

    Parameters
    ----------
    shape : OCP.TopoDS.TopoDS_Shape
        Lengths in mm.
    chordal_tolerance_mm, angular_tolerance_deg : float
        As for :func:`tessellate`.
    curved_only : bool
        Measure only the faces that are not planes (a plane's triangles lie on it: their zeros
        would dilute the percentiles).

    Returns
    -------
    dict
        ``vertices``, ``centroids``, ``edge_midpoints``: ndarray (k,) of distances, mm;
        ``n_triangles`` (int, of the measured faces); ``seconds`` (float): the time the
        tessellation took (meshing and extraction, not the measuring).
    """
    m = _ocp(None)
    t0 = time.perf_counter()
    with _quiet(m):
        _mesh(m, shape, chordal_tolerance_mm, angular_tolerance_deg)
        faces = list(_face_meshes(m, shape))
    seconds = time.perf_counter() - t0
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.GeomAbs import GeomAbs_SurfaceType

    surface = _static(m["BRep"].BRep_Tool, "Surface")
    gp_Pnt = m["gp"].gp_Pnt
    out = {"vertices": [], "centroids": [], "edge_midpoints": []}
    n_tri = 0
    for face, nodes, tris in faces:
        if nodes is None or (curved_only and BRepAdaptor_Surface(face).GetType()
                             == GeomAbs_SurfaceType.GeomAbs_Plane):
            continue
        n_tri += len(tris)
        surf = surface(face)  # with the face's placement applied
        proj = m["GeomAPI"].GeomAPI_ProjectPointOnSurf()
        a, b, c = nodes[tris[:, 0]], nodes[tris[:, 1]], nodes[tris[:, 2]]
        mids = np.concatenate([(a + b) / 2, (b + c) / 2, (c + a) / 2])
        for key, pts in (("vertices", nodes), ("centroids", (a + b + c) / 3), ("edge_midpoints", mids)):
            d = np.empty(len(pts))
            for i, p in enumerate(pts):
                proj.Init(gp_Pnt(*p), surf)
                d[i] = proj.LowerDistance() if proj.NbPoints() else np.nan
            out[key].append(d)
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    res.update(n_triangles=n_tri, seconds=seconds)
    return res
