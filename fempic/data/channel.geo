// fempic: the rig's quasi-2D channel with its feed section, discharge section, orifice and
// obstacle.  The single source of fempic's geometry: fempic.geometry sets these constants
// through ONELAB ("Parameters/<name>") and opens this file; from the shell, set them with
//   gmsh -setnumber W 0.2 -setnumber shape 2 meshes/channel.geo -2 -o channel.msh
//   gmsh -setnumber dim 3 meshes/channel.geo -3 -o channel3d.msh
// Defaults: the paper's case 1 (160 mm x 400 mm x 15 mm channel, 20 mm cylinder).  SI units.
//
// Coordinates (docs/architecture.md): x lateral in [-W/2, W/2] (0 on the centre line), y up.
//   discharge section  y in [-Ho, 0]      its bottom y = -Ho: orifice |x| <= Wo/2 ("outlet"),
//                                         the rest "walls"
//   channel proper     y in [0, H]        obstacle centred at (0, Yc)
//   feed section       y in [H, H + Hf]   its top y = H + Hf is the "inlet"
//   3D: the plane is extruded over z in [0, D]; every obstacle spans the depth (the rig's
//   obstacles sit between the glass walls), so a "cube" is a square prism L x L x D.
// Physical groups (fempic.geometry.TAGS): fluid 1, inlet 2, outlet 3, walls 4, obstacle 5.

SetFactory("OpenCASCADE");

DefineConstant[
  W     = {0.160,   Name "Parameters/W"},      // channel width (x), m
  H     = {0.400,   Name "Parameters/H"},      // channel height (y = 0 .. H), m
  D     = {0.015,   Name "Parameters/D"},      // depth, the quasi-2D gap (z, 3D only), m
  Hf    = {0.040,   Name "Parameters/Hf"},     // feed section height above y = H, m
  Ho    = {0.040,   Name "Parameters/Ho"},     // discharge section height below y = 0, m
  Wo    = {0.0113,  Name "Parameters/Wo"},     // orifice width, m (case 1, calibrated)
  shape = {1,       Name "Parameters/shape"},  // obstacle: 0 none, 1 cylinder, 2 plate, 3 cube
  L     = {0.020,   Name "Parameters/L"},      // obstacle size: diameter / plate width / side, m
  Yc    = {0.200,   Name "Parameters/Yc"},     // obstacle centre height, m
  T     = {0.004,   Name "Parameters/T"},      // plate thickness (along y), m
  h     = {0.00333, Name "Parameters/h"},      // element size away from the obstacle, m
  h_obs = {0.0015,  Name "Parameters/h_obs"},  // element size at the obstacle, m
  h_out = {0,       Name "Parameters/h_out"},  // element size at the orifice's edges, m (0: h)
  grow  = {0.2,     Name "Parameters/grow"},   // element-size growth per unit distance
  dim   = {2,       Name "Parameters/dim"}     // 2: triangles in the x-y plane; 3: tetrahedra
];

If (dim != 2 && dim != 3)
  Error("channel.geo: dim = %g, must be 2 or 3", dim);
  Abort;
EndIf
If (shape != 0 && shape != 1 && shape != 2 && shape != 3)
  Error("channel.geo: shape = %g, must be 0 (none), 1 (cylinder), 2 (plate) or 3 (cube)", shape);
  Abort;
EndIf
If (Wo <= 0 || Wo >= W)
  Error("channel.geo: Wo = %g, must be in (0, W = %g)", Wo, W);
  Abort;
EndIf

ymin = -Ho;
ymax = H + Hf;
eps = 1e-4 * W;   // bounding-box slack for picking boundary entities

// The outer boundary: a rectangle whose bottom edge is split at the orifice's ends.
p = newp;
Point(p)     = {-W/2,  ymin, 0};
Point(p + 1) = {-Wo/2, ymin, 0};
Point(p + 2) = { Wo/2, ymin, 0};
Point(p + 3) = { W/2,  ymin, 0};
Point(p + 4) = { W/2,  ymax, 0};
Point(p + 5) = {-W/2,  ymax, 0};
l = newl;
For i In {0:5}
  Line(l + i) = {p + i, p + (i + 1) % 6};
EndFor
cl = newll;
Curve Loop(cl) = {l:l + 5};
box = news;
Plane Surface(box) = {cl};

// The obstacle, cut out with an OpenCASCADE boolean difference.
If (shape == 1)
  obs = news;
  Disk(obs) = {0, Yc, 0, L/2};
ElseIf (shape == 2)
  obs = news;
  Rectangle(obs) = {-L/2, Yc - T/2, 0, L, T};
ElseIf (shape == 3)
  obs = news;
  Rectangle(obs) = {-L/2, Yc - L/2, 0, L, L};
EndIf
If (shape > 0)
  fluid() = BooleanDifference{ Surface{box}; Delete; }{ Surface{obs}; Delete; };
Else
  fluid() = {box};
EndIf

// Curves of the plane: the obstacle's are the only ones strictly inside the outer rectangle.
inlet() = Curve In BoundingBox{-W/2 - eps, ymax - eps, -eps, W/2 + eps, ymax + eps, eps};
outlet() = Curve In BoundingBox{-Wo/2 - eps, ymin - eps, -eps, Wo/2 + eps, ymin + eps, eps};
obst() = Curve In BoundingBox{-W/2 + eps, ymin + eps, -eps, W/2 - eps, ymax - eps, eps};

// Element size: h_obs on the obstacle and h_out at the orifice's two edges (if h_out > 0),
// each growing linearly (rate `grow`) to h away from them.
Mesh.MeshSizeExtendFromBoundary = 0;
Mesh.MeshSizeFromPoints = 0;
Mesh.MeshSizeFromCurvature = 0;
Mesh.MeshSizeMax = h;
Mesh.ElementOrder = 1;
fields() = {};
If (shape > 0)
  Field[1] = Distance;
  Field[1].CurvesList = {obst()};
  Field[1].NumPointsPerCurve = Ceil(4 * (2 * L + 2 * T + Pi * L) / h_obs) + 20;
  Field[2] = Threshold;
  Field[2].InField = 1;
  Field[2].SizeMin = h_obs;
  Field[2].SizeMax = h;
  Field[2].DistMin = h_obs;
  Field[2].DistMax = h_obs + Max((h - h_obs) / grow, h_obs);
  fields() += {2};
EndIf
If (h_out > 0)
  edges() = Point In BoundingBox{-Wo/2 - eps, ymin - eps, -eps, -Wo/2 + eps, ymin + eps, eps};
  edges() += Point In BoundingBox{Wo/2 - eps, ymin - eps, -eps, Wo/2 + eps, ymin + eps, eps};
  Field[3] = Distance;
  Field[3].PointsList = {edges()};
  Field[4] = Threshold;
  Field[4].InField = 3;
  Field[4].SizeMin = h_out;
  Field[4].SizeMax = h;
  Field[4].DistMin = h_out;
  Field[4].DistMax = h_out + Max((h - h_out) / grow, h_out);
  fields() += {4};
EndIf
If (#fields() == 1)
  Background Field = fields(0);
ElseIf (#fields() == 2)
  Field[5] = Min;
  Field[5].FieldsList = {fields()};
  Background Field = 5;
EndIf

If (dim == 2)
  walls() = Abs(Boundary{ Surface{fluid()}; });
  walls() -= {inlet(), outlet(), obst()};
  Physical Surface("fluid", 1) = {fluid()};
  Physical Curve("inlet", 2) = {inlet()};
  Physical Curve("outlet", 3) = {outlet()};
  Physical Curve("walls", 4) = {walls()};
  If (shape > 0)
    Physical Curve("obstacle", 5) = {obst()};
  EndIf
Else
  // Structured extrusion over the depth: each prism is split into tetrahedra (no Recombine).
  nl = Max(2, Ceil(D / h));
  ext() = Extrude {0, 0, D} { Surface{fluid()}; Layers{nl}; };
  vol = ext(1);
  inlet3() = Surface In BoundingBox{-W/2 - eps, ymax - eps, -eps, W/2 + eps, ymax + eps, D + eps};
  outlet3() = Surface In BoundingBox{-Wo/2 - eps, ymin - eps, -eps, Wo/2 + eps, ymin + eps, D + eps};
  obst3() = Surface In BoundingBox{-W/2 + eps, ymin + eps, -eps, W/2 - eps, ymax - eps, D + eps};
  walls3() = Abs(Boundary{ Volume{vol}; });
  walls3() -= {inlet3(), outlet3(), obst3()};
  Physical Volume("fluid", 1) = {vol};
  Physical Surface("inlet", 2) = {inlet3()};
  Physical Surface("outlet", 3) = {outlet3()};
  Physical Surface("walls", 4) = {walls3()};
  If (shape > 0)
    Physical Surface("obstacle", 5) = {obst3()};
  EndIf
EndIf
