//! Binary little-endian PLY encodings of coloured points and meshes, byte encoding only (the
//! caller writes the file). Vertices are `float x y z` and `uchar red green blue`; mesh faces are
//! `list uchar int vertex_indices` (what Open3D, MeshLab, Blender and CloudCompare read).

use crate::mcubes::Mesh;
use crate::{ReconError, check_size};

fn header(vertices: usize, faces: Option<usize>) -> String {
    let mut h = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {vertices}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n"
    );
    if let Some(f) = faces {
        h.push_str(&format!(
            "element face {f}\nproperty list uchar int vertex_indices\n"
        ));
    }
    h.push_str("end_header\n");
    h
}

fn push_vertex(out: &mut Vec<u8>, p: &[f32; 3], c: &[u8; 3]) {
    for v in p {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(c);
}

/// A coloured point cloud (`points[i]` with `colors[i]`).
pub fn encode_points(points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<Vec<u8>, ReconError> {
    check_size("colors", colors.len(), points.len())?;
    let h = header(points.len(), None);
    let mut out = Vec::with_capacity(h.len() + 15 * points.len());
    out.extend_from_slice(h.as_bytes());
    for (p, c) in points.iter().zip(colors) {
        push_vertex(&mut out, p, c);
    }
    Ok(out)
}

/// A coloured triangle mesh.
pub fn encode_mesh(mesh: &Mesh) -> Result<Vec<u8>, ReconError> {
    check_size("colors", mesh.colors.len(), mesh.vertices.len())?;
    let n = mesh.vertices.len();
    if let Some(&i) = mesh.faces.iter().flatten().find(|&&i| i as usize >= n) {
        return Err(ReconError::Param {
            name: "faces",
            reason: format!("vertex index {i} of {n} vertices"),
        });
    }
    let h = header(n, Some(mesh.faces.len()));
    let mut out = Vec::with_capacity(h.len() + 15 * n + 13 * mesh.faces.len());
    out.extend_from_slice(h.as_bytes());
    for (p, c) in mesh.vertices.iter().zip(&mesh.colors) {
        push_vertex(&mut out, p, c);
    }
    for f in &mesh.faces {
        out.push(3);
        for &i in f {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_and_mesh_layouts() {
        let b = encode_points(&[[1.0, 2.0, -3.5]], &[[10, 20, 30]]).unwrap();
        let text = String::from_utf8_lossy(&b);
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(text.starts_with("ply\nformat binary_little_endian 1.0\nelement vertex 1\n"));
        assert_eq!(b.len(), end + 15);
        assert_eq!(&b[end..end + 4], &1.0f32.to_le_bytes());
        assert_eq!(&b[end + 8..end + 12], &(-3.5f32).to_le_bytes());
        assert_eq!(&b[end + 12..], &[10, 20, 30]);
        assert!(encode_points(&[[0.0; 3]], &[]).is_err());

        let m = Mesh {
            vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            colors: vec![[255, 0, 0]; 3],
            faces: vec![[0, 1, 2]],
        };
        let b = encode_mesh(&m).unwrap();
        let text = String::from_utf8_lossy(&b);
        assert!(
            text.contains("element face 1\nproperty list uchar int vertex_indices\nend_header\n")
        );
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert_eq!(b.len(), end + 3 * 15 + 13);
        assert_eq!(&b[end + 45..], &[3, 0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
        let bad = Mesh {
            faces: vec![[0, 1, 3]],
            ..m
        };
        assert!(encode_mesh(&bad).is_err());
    }
}
