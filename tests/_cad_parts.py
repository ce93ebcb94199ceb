"""Parts made with OCP (the extra batloc[cad]) and written to STEP/IGES: for tests/test_cad.py and
bench/bench_cad.py. OCP is imported inside the functions, so importing this module needs no OCP."""
from __future__ import annotations

from batloc import cad


def quiet():
    from OCP.Message import Message, Message_Gravity

    for p in Message.DefaultMessenger_s().Printers():
        p.SetTraceLevel(Message_Gravity.Message_Fail)


def filleted_box(a=40.0, b=30.0, c=20.0, r=3.0):
    from OCP.BRepFilletAPI import BRepFilletAPI_MakeFillet
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.TopAbs import TopAbs_EDGE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    box = BRepPrimAPI_MakeBox(a, b, c).Shape()
    fillet = BRepFilletAPI_MakeFillet(box)
    ex = TopExp_Explorer(box, TopAbs_EDGE)
    while ex.More():
        fillet.Add(r, cad._static(TopoDS, "Edge")(ex.Current()))
        ex.Next()
    return fillet.Shape()


def cylinder(r=10.0, h=25.0):
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder

    return BRepPrimAPI_MakeCylinder(r, h).Shape()


def moved(shape, dx, dy, dz):
    from OCP.gp import gp_Trsf, gp_Vec
    from OCP.TopLoc import TopLoc_Location

    t = gp_Trsf()
    t.SetTranslation(gp_Vec(dx, dy, dz))
    return shape.Moved(TopLoc_Location(t))


def compound(*shapes):
    from OCP.TopoDS import TopoDS_Builder, TopoDS_Compound

    b, c = TopoDS_Builder(), TopoDS_Compound()
    b.MakeCompound(c)
    for s in shapes:
        b.Add(c, s)
    return c


def write_step(shape, path, unit="MM"):
    """Write ``shape`` (mm) to a STEP file whose declared length unit is ``unit`` ("MM", "M", ...)."""
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Controller, STEPControl_Writer

    quiet()
    STEPControl_Controller.Init_s()  # registers the settings; a writer reads them when it is made
    Interface_Static.SetCVal_s("write.step.unit", unit)
    try:
        w = STEPControl_Writer()
        w.Transfer(shape, STEPControl_AsIs)
        assert w.Write(str(path)).name == "IFSelect_RetDone"
    finally:
        Interface_Static.SetCVal_s("write.step.unit", "MM")
    return path


def write_iges(shape, path, unit="MM", brep_mode=1):
    """Write ``shape`` (mm) to IGES in ``unit``; ``brep_mode`` 1: B-rep solids, 0: trimmed surfaces."""
    from OCP.IGESControl import IGESControl_Writer

    quiet()
    w = IGESControl_Writer(unit, brep_mode)  # brep_mode 0: trimmed surfaces without a shell
    w.AddShape(shape)
    w.ComputeModel()
    assert w.Write(str(path))
    return path
