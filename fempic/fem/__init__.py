"""The finite-element side: the dolfinx version layer (compat), the rig's mesh (geometry),
point location and tracking (locate), mesh -> parcels (interpolation), parcels -> mesh
(projection)."""
