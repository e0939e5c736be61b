"""Pictures: matplotlib figures, the viser scene and inspector, ipywidgets/ipympl drawing, animations. Nothing else
imports this package."""
