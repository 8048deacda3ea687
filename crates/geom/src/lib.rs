//! Geodesy (WGS84, ECEF, ENU, NED), rotations and poses with frames in their names, and COLMAP camera models with Jacobians.
