// Box2D 2.3's narrow phase for one terrain edge (static, frame = world) against one
// lander polygon, mirroring collide.py: b2CollideEdgeAndPolygon (b2EPCollider) for a
// lone two-sided edge, b2ClipSegmentToLine and b2WorldManifold.
#pragma once

#include "bodies.h"

namespace ll {

inline constexpr float RADIUS = POLYGON_RADIUS;  // polygon and edge skins
inline constexpr float TOTAL_RADIUS = 2.0f * POLYGON_RADIUS;
inline constexpr int MANIFOLD_FACE_A = 1;
inline constexpr int MANIFOLD_FACE_B = 2;
inline constexpr int MAX_SHAPE_VERTS = 6;

struct Shape {
  int n;
  float verts[MAX_SHAPE_VERTS][2];
  float normals[MAX_SHAPE_VERTS][2];
  float centroid[2];
};

template <int N>
inline constexpr Shape make_shape(const float (&verts)[N][2], const float (&normals)[N][2], const float (&centroid)[2]) {
  Shape s{N, {}, {}, {centroid[0], centroid[1]}};
  for (int i = 0; i < N; ++i) {
    s.verts[i][0] = verts[i][0];
    s.verts[i][1] = verts[i][1];
    s.normals[i][0] = normals[i][0];
    s.normals[i][1] = normals[i][1];
  }
  return s;
}

inline constexpr Shape HULL_SHAPE = make_shape(HULL_VERTS, HULL_NORMALS, HULL_CENTROID);
inline constexpr Shape LEG_SHAPE = make_shape(LEG_VERTS, LEG_NORMALS, LEG_CENTROID);

inline const Shape& body_shape(int b) { return b == HULL ? HULL_SHAPE : LEG_SHAPE; }

inline int32_t feature_key(int32_t index_a, int32_t index_b, int32_t type_a, int32_t type_b) {
  return index_a + 256 * index_b + 65536 * type_a + 16777216 * type_b;
}

// b2Manifold of one edge (A) / polygon (B) pair; unused points are zero.
struct Manifold {
  int32_t count;
  int32_t kind;
  float normal[2];
  float point[2];
  float points[2][2];
  int32_t ids[2];
};

inline Manifold empty_manifold() { return Manifold{0, 1, {0.0f, 0.0f}, {0.0f, 0.0f}, {{0.0f, 0.0f}, {0.0f, 0.0f}}, {-1, -1}}; }

// A clip vertex: position and its contact feature (indexA, indexB, typeA, typeB).
struct ClipVertex {
  float v[2];
  int32_t ia, ib, ta, tb;
};

// b2ClipSegmentToLine on two input points; returns the output count.
inline int clip_segment(const ClipVertex in[2], float nx, float ny, float offset, int32_t vertex_index_a,
                        ClipVertex out[2]) {
  const float d0 = (nx * in[0].v[0] + ny * in[0].v[1]) - offset;
  const float d1 = (nx * in[1].v[0] + ny * in[1].v[1]) - offset;
  const bool in0 = d0 <= 0.0f, in1 = d1 <= 0.0f, cross = d0 * d1 < 0.0f;
  const float interp = d0 / (cross ? d0 - d1 : 1.0f);
  // The new point names the reference vertex it was clipped at and vIn[0]'s indexB.
  ClipVertex x;
  x.v[0] = in[0].v[0] + interp * (in[1].v[0] - in[0].v[0]);
  x.v[1] = in[0].v[1] + interp * (in[1].v[1] - in[0].v[1]);
  x.ia = vertex_index_a;
  x.ib = in[0].ib;
  x.ta = FEATURE_VERTEX;
  x.tb = FEATURE_FACE;
  out[0] = in0 ? in[0] : (in1 ? in[1] : x);
  out[1] = (in0 && in1) ? in[1] : x;
  return int(in0) + int(in1) + int(cross);
}

// b2CollideEdgeAndPolygon for a lone edge (x1, y1, x2, y2) at the world origin and a
// polygon body with transform xf. Returns the manifold (A = edge, B = polygon).
inline Manifold collide_edge_polygon(const Shape& shape, const float edge[4], const Xf& xf) {
  const int n = shape.n;
  const float v1x = edge[0], v1y = edge[1], v2x = edge[2], v2y = edge[3];

  float cbx, cby;
  mul_xf(xf, shape.centroid[0], shape.centroid[1], cbx, cby);
  float e1x, e1y;
  normalize(v2x - v1x, v2y - v1y, e1x, e1y);
  const float n1x = e1y, n1y = -e1x;
  const float offset1 = n1x * (cbx - v1x) + n1y * (cby - v1y);
  const bool front = offset1 >= 0.0f;
  const float nx = front ? n1x : -n1x;
  const float ny = front ? n1y : -n1y;

  // Polygon B in frame A (= world).
  float wvx[MAX_SHAPE_VERTS] = {}, wvy[MAX_SHAPE_VERTS] = {}, wnx[MAX_SHAPE_VERTS] = {}, wny[MAX_SHAPE_VERTS] = {};
  for (int i = 0; i < n; ++i) {
    mul_xf(xf, shape.verts[i][0], shape.verts[i][1], wvx[i], wvy[i]);
    wnx[i] = xf.c * shape.normals[i][0] - xf.s * shape.normals[i][1];
    wny[i] = xf.s * shape.normals[i][0] + xf.c * shape.normals[i][1];
  }
  float edge_sep = nx * (wvx[0] - v1x) + ny * (wvy[0] - v1y);
  float poly_s[MAX_SHAPE_VERTS] = {}, dots[MAX_SHAPE_VERTS] = {};
  bool separated = false;
  for (int i = 0; i < n; ++i) {
    if (i > 0) edge_sep = fmin_nan(edge_sep, nx * (wvx[i] - v1x) + ny * (wvy[i] - v1y));
    const float pnx = -wnx[i], pny = -wny[i];
    const float s1 = pnx * (wvx[i] - v1x) + pny * (wvy[i] - v1y);
    const float s2 = pnx * (wvx[i] - v2x) + pny * (wvy[i] - v2y);
    poly_s[i] = fmin_nan(s1, s2);
    separated = separated || poly_s[i] > TOTAL_RADIUS;
    dots[i] = nx * wnx[i] + ny * wny[i];
  }
  float poly_sep;
  const int poly_index = first_argmax(poly_s, n, &poly_sep);
  // Any polygon axis beyond the radius ends ComputePolygonSeparation with a separation
  // above the radius, and Collide returns without points.
  separated = separated || edge_sep > TOTAL_RADIUS;
  // Hysteresis: k_relativeTol = 0.98, k_absoluteTol = 0.001.
  const bool use_poly = poly_sep > 0.98f * edge_sep + 0.001f;

  ClipVertex ie[2];
  int32_t rf_i1, rf_i2;
  float rf_v1[2], rf_v2[2], rf_n[2];
  if (use_poly) {  // face B (polygon)
    const int pi1 = poly_index;
    const int pi2 = pi1 + 1 < n ? pi1 + 1 : 0;
    ie[0] = ClipVertex{{v1x, v1y}, 0, pi1, FEATURE_VERTEX, FEATURE_FACE};
    ie[1] = ClipVertex{{v2x, v2y}, 0, pi1, FEATURE_VERTEX, FEATURE_FACE};
    rf_i1 = pi1;
    rf_i2 = pi2;
    rf_v1[0] = wvx[pi1];
    rf_v1[1] = wvy[pi1];
    rf_v2[0] = wvx[pi2];
    rf_v2[1] = wvy[pi2];
    rf_n[0] = wnx[pi1];
    rf_n[1] = wny[pi1];
  } else {  // face A (edge)
    const int best = first_argmin(dots, n);
    const int i2 = best + 1 < n ? best + 1 : 0;
    ie[0] = ClipVertex{{wvx[best], wvy[best]}, 0, best, FEATURE_FACE, FEATURE_VERTEX};
    ie[1] = ClipVertex{{wvx[i2], wvy[i2]}, 0, i2, FEATURE_FACE, FEATURE_VERTEX};
    rf_i1 = front ? 0 : 1;
    rf_i2 = front ? 1 : 0;
    rf_v1[0] = front ? v1x : v2x;
    rf_v1[1] = front ? v1y : v2y;
    rf_v2[0] = front ? v2x : v1x;
    rf_v2[1] = front ? v2y : v1y;
    rf_n[0] = nx;
    rf_n[1] = ny;
  }

  const float sn1x = rf_n[1], sn1y = -rf_n[0];
  const float sn2x = -sn1x, sn2y = -sn1y;
  const float so1 = sn1x * rf_v1[0] + sn1y * rf_v1[1];
  const float so2 = sn2x * rf_v2[0] + sn2y * rf_v2[1];
  ClipVertex cp1[2], cp2[2];
  const int k1 = clip_segment(ie, sn1x, sn1y, so1, rf_i1, cp1);
  const int k2 = clip_segment(cp1, sn2x, sn2y, so2, rf_i2, cp2);
  const bool clipped_ok = k1 >= 2 && k2 >= 2;

  bool keep[2];
  float pts[2][2];
  int32_t ids[2];
  for (int j = 0; j < 2; ++j) {
    const float sep = rf_n[0] * (cp2[j].v[0] - rf_v1[0]) + rf_n[1] * (cp2[j].v[1] - rf_v1[1]);
    keep[j] = sep <= TOTAL_RADIUS && clipped_ok && !separated;
    if (use_poly) {  // points stay in frame A, ids swapped (A <-> B)
      pts[j][0] = cp2[j].v[0];
      pts[j][1] = cp2[j].v[1];
      ids[j] = feature_key(cp2[j].ib, cp2[j].ia, cp2[j].tb, cp2[j].ta);
    } else {  // points go to B's frame
      mul_t_xf(xf, cp2[j].v[0], cp2[j].v[1], pts[j][0], pts[j][1]);
      ids[j] = feature_key(cp2[j].ia, cp2[j].ib, cp2[j].ta, cp2[j].tb);
    }
  }

  Manifold m = empty_manifold();
  // Compact: a rejected first point lets the second become point 0.
  for (int j = 0; j < 2; ++j) {
    if (!keep[j]) continue;
    m.points[m.count][0] = pts[j][0];
    m.points[m.count][1] = pts[j][1];
    m.ids[m.count] = ids[j];
    m.count += 1;
  }
  if (use_poly) {
    m.normal[0] = shape.normals[poly_index][0];
    m.normal[1] = shape.normals[poly_index][1];
    m.point[0] = shape.verts[poly_index][0];
    m.point[1] = shape.verts[poly_index][1];
    m.kind = MANIFOLD_FACE_B;
  } else {
    m.normal[0] = rf_n[0];
    m.normal[1] = rf_n[1];
    m.point[0] = rf_v1[0];
    m.point[1] = rf_v1[1];
    m.kind = MANIFOLD_FACE_A;
  }
  return m;
}

// b2WorldManifold::Initialize with A = identity and both skins RADIUS: the normal
// (from A to B) and the two points in world coordinates. `points`, `normal`, `point`
// and `kind` are the manifold's (or a contact slot's) fields.
inline void world_points(int32_t kind, const float normal_in[2], const float point[2], const float points[2][2],
                         const Xf& xf, float normal[2], float out[2][2]) {
  const float ra = RADIUS, rb = RADIUS;
  if (kind == MANIFOLD_FACE_A) {
    const float nax = normal_in[0], nay = normal_in[1];
    for (int j = 0; j < 2; ++j) {
      float cpx, cpy;
      mul_xf(xf, points[j][0], points[j][1], cpx, cpy);
      const float d_a = (cpx - point[0]) * nax + (cpy - point[1]) * nay;
      out[j][0] = 0.5f * ((cpx + (ra - d_a) * nax) + (cpx - rb * nax));
      out[j][1] = 0.5f * ((cpy + (ra - d_a) * nay) + (cpy - rb * nay));
    }
    normal[0] = nax;
    normal[1] = nay;
  } else {
    const float nbx = xf.c * normal_in[0] - xf.s * normal_in[1];
    const float nby = xf.s * normal_in[0] + xf.c * normal_in[1];
    float ppx, ppy;
    mul_xf(xf, point[0], point[1], ppx, ppy);
    for (int j = 0; j < 2; ++j) {
      const float qx = points[j][0], qy = points[j][1];
      const float d_b = (qx - ppx) * nbx + (qy - ppy) * nby;
      out[j][0] = 0.5f * ((qx - ra * nbx) + (qx + (rb - d_b) * nbx));
      out[j][1] = 0.5f * ((qy - ra * nby) + (qy + (rb - d_b) * nby));
    }
    normal[0] = -nbx;
    normal[1] = -nby;
  }
}

}  // namespace ll
