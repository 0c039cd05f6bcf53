//! OpenCV FileStorage files, XML and YAML, as calibrations are stored in the MVDet layout
//! (Wildtrack's and MultiviewX's `calibrations/intrinsic*/intr_<cam>.xml` and
//! `calibrations/extrinsic/extr_<cam>.xml`) and as OpenCV's calibration tools write them.
//!
//! Only the top level of the file is read, which is all a calibration holds. A node is either
//! an `opencv-matrix` (`rows`, `cols`, `dt`, `data`) or a plain value: a whitespace-separated
//! list of numbers in XML (`<rvec>1.7 0.4 -0.3</rvec>`), a flow sequence `[1.7, 0.4, -0.3]` or
//! a scalar in YAML. Nested maps and other node types are skipped. Errors name the file and the
//! node.
//!
//! The XML form is read with `roxmltree`. The YAML form is read by a small parser written for
//! the subset OpenCV writes (`%YAML:1.0` header, `!!opencv-matrix` tags, flow sequences that
//! span lines), which general YAML parsers refuse (the `%YAML:1.0` directive is not valid YAML
//! 1.2 and the tags are unknown to them).
//!
//! ```
//! use sslcounter_geometry::filestorage::FileStorage;
//! let xml = r#"<?xml version="1.0"?>
//! <opencv_storage>
//! <camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt>
//!   <data>1000. 0. 960. 0. 1000. 540. 0. 0. 1.</data></camera_matrix>
//! <rvec>0.1 0.2 0.3</rvec>
//! </opencv_storage>"#;
//! let fs = FileStorage::parse(xml, std::path::Path::new("intr_Camera1.xml"))?;
//! assert_eq!(fs.matrix("camera_matrix", 3, 3)?[2], 960.0);
//! assert_eq!(fs.numbers("rvec")?, vec![0.1, 0.2, 0.3]);
//! # Ok::<(), sslcounter_geometry::GeometryError>(())
//! ```

use std::path::{Path, PathBuf};

use crate::error::GeometryError;

/// One top-level node of a FileStorage file.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    /// An `opencv-matrix`: `rows x cols` values, row-major.
    Matrix {
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
        /// The values, row-major.
        data: Vec<f64>,
    },
    /// A number or a list of numbers.
    Numbers(Vec<f64>),
    /// Any other scalar (a string), kept as written.
    Text(String),
}

/// The top-level nodes of a FileStorage file, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct FileStorage {
    path: PathBuf,
    nodes: Vec<(String, Node)>,
}

impl FileStorage {
    /// Reads and parses a FileStorage file (XML or YAML, told apart by its content).
    pub fn read(path: &Path) -> Result<Self, GeometryError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| GeometryError::Io { path: path.to_path_buf(), source })?;
        Self::parse(&text, path)
    }

    /// Parses the text of a FileStorage file; `path` names it in errors. Text that starts (after
    /// white space) with `<` is XML, anything else YAML.
    pub fn parse(text: &str, path: &Path) -> Result<Self, GeometryError> {
        if text.trim_start().starts_with('<') {
            parse_xml(text, path)
        } else {
            parse_yaml(text, path)
        }
    }

    /// The file these nodes were read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The nodes, in file order.
    pub fn nodes(&self) -> &[(String, Node)] {
        &self.nodes
    }

    /// The node called `name` (the first one, when a name repeats).
    pub fn get(&self, name: &str) -> Option<&Node> {
        self.nodes.iter().find(|(n, _)| n == name).map(|(_, node)| node)
    }

    fn error(&self, node: &str, detail: impl Into<String>) -> GeometryError {
        GeometryError::Calibration { path: self.path.clone(), field: node.to_string(), detail: detail.into() }
    }

    /// The numbers of node `name`, whatever its shape (a matrix's values row-major, a list or a
    /// scalar). Every value is finite.
    pub fn numbers(&self, name: &str) -> Result<Vec<f64>, GeometryError> {
        match self.get(name) {
            None => Err(self.error(name, "node is missing")),
            Some(Node::Matrix { data, .. }) | Some(Node::Numbers(data)) => Ok(data.clone()),
            Some(Node::Text(t)) => Err(self.error(name, format!("expected numbers, found `{t}`"))),
        }
    }

    /// The values of node `name` as a `rows x cols` matrix, row-major: an `opencv-matrix` of
    /// that shape, or a list of `rows * cols` numbers (a vector stored as `3 x 1` or `1 x 3` is
    /// accepted for either shape when one dimension is 1).
    pub fn matrix(&self, name: &str, rows: usize, cols: usize) -> Result<Vec<f64>, GeometryError> {
        let data = self.numbers(name)?;
        if let Some(Node::Matrix { rows: r, cols: c, .. }) = self.get(name) {
            let vector = (rows == 1 || cols == 1) && (*r == 1 || *c == 1);
            if (*r, *c) != (rows, cols) && !(vector && r * c == rows * cols) {
                return Err(self.error(name, format!("expected a {rows}x{cols} matrix, found {r}x{c}")));
            }
        }
        if data.len() != rows * cols {
            return Err(self.error(
                name,
                format!("expected {} values ({rows}x{cols}), found {}", rows * cols, data.len()),
            ));
        }
        Ok(data)
    }
}

/// A finite number, or an error naming the node.
fn number(raw: &str, path: &Path, node: &str) -> Result<f64, GeometryError> {
    let err = |detail: String| GeometryError::Calibration {
        path: path.to_path_buf(),
        field: node.to_string(),
        detail,
    };
    let v: f64 = raw.trim().parse().map_err(|_| err(format!("`{}` is not a number", raw.trim())))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(err(format!("must be finite, got {}", raw.trim())))
    }
}

/// Whitespace- or comma-separated numbers.
fn numbers(text: &str, path: &Path, node: &str) -> Result<Vec<f64>, GeometryError> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| number(s, path, node))
        .collect()
}

/// A plain value: numbers when every item parses as one (each must be finite), else text.
fn plain(text: &str, path: &Path, node: &str) -> Result<Node, GeometryError> {
    let items: Vec<&str> =
        text.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
    let parsed: Option<Vec<f64>> = items.iter().map(|s| s.parse::<f64>().ok()).collect();
    match parsed {
        Some(v) if !v.is_empty() => {
            if let Some(bad) = items.iter().zip(&v).find(|(_, x)| !x.is_finite()) {
                return Err(GeometryError::Calibration {
                    path: path.to_path_buf(),
                    field: node.to_string(),
                    detail: format!("must be finite, got {}", bad.0),
                });
            }
            Ok(Node::Numbers(v))
        }
        _ => Ok(Node::Text(text.trim().trim_matches('"').to_string())),
    }
}

/// A matrix from its `rows`, `cols` and `data` texts, checked.
fn matrix(rows: &str, cols: &str, data: &str, path: &Path, node: &str) -> Result<Node, GeometryError> {
    let err = |detail: String| GeometryError::Calibration {
        path: path.to_path_buf(),
        field: node.to_string(),
        detail,
    };
    let dim = |raw: &str, what: &str| -> Result<usize, GeometryError> {
        raw.trim()
            .parse::<usize>()
            .map_err(|_| err(format!("{what}: `{}` is not a whole number", raw.trim())))
    };
    let (r, c) = (dim(rows, "rows")?, dim(cols, "cols")?);
    // Checked: the dimensions are the file's, and their product must not wrap.
    let count = r.checked_mul(c).ok_or_else(|| err(format!("a {r}x{c} matrix is too large")))?;
    let data = numbers(data, path, &format!("{node}.data"))?;
    if data.len() != count {
        return Err(err(format!("data holds {} values for a {r}x{c} matrix", data.len())));
    }
    Ok(Node::Matrix { rows: r, cols: c, data })
}

fn parse_xml(text: &str, path: &Path) -> Result<FileStorage, GeometryError> {
    let err = |field: &str, detail: String| GeometryError::Calibration {
        path: path.to_path_buf(),
        field: field.to_string(),
        detail,
    };
    let doc = roxmltree::Document::parse(text).map_err(|e| err("xml", e.to_string()))?;
    let root = doc.root_element();
    if root.tag_name().name() != "opencv_storage" {
        return Err(err(
            root.tag_name().name(),
            "expected an OpenCV FileStorage file (root element opencv_storage)".into(),
        ));
    }
    let mut nodes = Vec::new();
    for child in root.children().filter(|n| n.is_element()) {
        let name = child.tag_name().name().to_string();
        let element = |tag: &str| -> Result<String, GeometryError> {
            child
                .children()
                .find(|n| n.is_element() && n.tag_name().name() == tag)
                .map(|n| n.text().unwrap_or("").to_string())
                .ok_or_else(|| err(&format!("{name}.{tag}"), "element is missing".into()))
        };
        let node = if child.attribute("type_id") == Some("opencv-matrix") {
            matrix(&element("rows")?, &element("cols")?, &element("data")?, path, &name)?
        } else if child.children().any(|n| n.is_element()) {
            continue; // a nested map: not part of a calibration
        } else {
            plain(child.text().unwrap_or(""), path, &name)?
        };
        nodes.push((name, node));
    }
    Ok(FileStorage { path: path.to_path_buf(), nodes })
}

/// One line of a YAML file without its comment, with its indentation.
struct Line<'a> {
    number: usize,
    indent: usize,
    text: &'a str,
}

fn yaml_lines(text: &str) -> Vec<Line<'_>> {
    text.lines()
        .enumerate()
        .filter_map(|(i, raw)| {
            // A `#` starts a comment unless inside quotes; calibration values hold no quotes
            // with `#` in them, so the first `#` outside a quoted string ends the line.
            let mut in_quotes = false;
            let mut end = raw.len();
            for (j, c) in raw.char_indices() {
                match c {
                    '"' => in_quotes = !in_quotes,
                    '#' if !in_quotes => {
                        end = j;
                        break;
                    }
                    _ => {}
                }
            }
            let line = raw[..end].trim_end();
            let trimmed = line.trim_start();
            if trimmed.is_empty() || trimmed.starts_with('%') || trimmed == "---" || trimmed == "..." {
                return None;
            }
            Some(Line { number: i + 1, indent: line.len() - trimmed.len(), text: trimmed })
        })
        .collect()
}

fn parse_yaml(text: &str, path: &Path) -> Result<FileStorage, GeometryError> {
    let err = |field: String, detail: String| GeometryError::Calibration {
        path: path.to_path_buf(),
        field,
        detail,
    };
    let lines = yaml_lines(text);
    let mut nodes = Vec::new();
    let mut i = 0;
    // Reads a value that may be a flow sequence spanning several lines, from `first` on line i.
    let flow = |first: &str, i: &mut usize, node: &str| -> Result<String, GeometryError> {
        let mut value = first.to_string();
        if value.starts_with('[') {
            while !value.contains(']') {
                *i += 1;
                let line = lines.get(*i).ok_or_else(|| {
                    err(node.to_string(), "flow sequence `[` is never closed with `]`".into())
                })?;
                value.push(' ');
                value.push_str(line.text);
            }
            let inner = value.trim_start_matches('[');
            let inner = inner.split(']').next().unwrap_or("");
            return Ok(inner.to_string());
        }
        Ok(value)
    };
    while i < lines.len() {
        let line = &lines[i];
        if line.indent > 0 {
            return Err(err(
                format!("line {}", line.number),
                format!("unexpected indentation before `{}`", line.text),
            ));
        }
        let (key, rest) = line.text.split_once(':').ok_or_else(|| {
            err(format!("line {}", line.number), format!("expected `name: value`, found `{}`", line.text))
        })?;
        let key = key.trim().trim_matches('"').to_string();
        let rest = rest.trim();
        if rest.starts_with("!!opencv-matrix") {
            // The matrix's fields follow, indented.
            let (mut rows, mut cols, mut data) = (None, None, None);
            i += 1;
            while i < lines.len() && lines[i].indent > 0 {
                let field = lines[i].text;
                let (name, value) = field.split_once(':').ok_or_else(|| {
                    err(
                        format!("{key} (line {})", lines[i].number),
                        format!("expected `name: value`, found `{field}`"),
                    )
                })?;
                let value = value.trim();
                match name.trim() {
                    "rows" => rows = Some(value.to_string()),
                    "cols" => cols = Some(value.to_string()),
                    "data" => data = Some(flow(value, &mut i, &key)?),
                    _ => {}
                }
                i += 1;
            }
            let missing = |what: &str| err(format!("{key}.{what}"), "is missing".into());
            let node = matrix(
                &rows.ok_or_else(|| missing("rows"))?,
                &cols.ok_or_else(|| missing("cols"))?,
                &data.ok_or_else(|| missing("data"))?,
                path,
                &key,
            )?;
            nodes.push((key, node));
            continue;
        }
        if rest.is_empty() || rest.starts_with("!!") || rest.starts_with('{') {
            // A nested map or another type: skip its indented lines.
            i += 1;
            while i < lines.len() && lines[i].indent > 0 {
                i += 1;
            }
            continue;
        }
        let value = flow(rest, &mut i, &key)?;
        let node = plain(&value, path, &key)?;
        nodes.push((key, node));
        i += 1;
    }
    Ok(FileStorage { path: path.to_path_buf(), nodes })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const XML: &str = r#"<?xml version="1.0"?>
<opencv_storage>
<camera_matrix type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    1.7e+03 0. 9.6e+02 0.
    1.7e+03 5.4e+02 0. 0. 1.</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix">
  <rows>1</rows>
  <cols>5</cols>
  <dt>d</dt>
  <data>
    -0.2 0.04 0. 0. 0.</data></distortion_coefficients>
<nested><a>1</a></nested>
<calibration_time>"Mon Jan 1"</calibration_time>
</opencv_storage>
"#;

    const YAML: &str = "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1.7e+03, 0., 9.6e+02, 0.,\n       1.7e+03, 5.4e+02, 0., 0., 1. ]\n# a comment\ndistortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ -0.2, 0.04, 0., 0., 0. ]\nrvec: [ 1.5, -0.5, 0.25 ]\nimage_width: 1920\nnested:\n   a: 1\ncalibration_time: \"Mon Jan 1\"\n";

    #[test]
    fn xml_and_yaml_forms_read_the_same() {
        let p = Path::new("intr.xml");
        for text in [XML, YAML] {
            let fs = FileStorage::parse(text, p).unwrap();
            let k = fs.matrix("camera_matrix", 3, 3).unwrap();
            assert_eq!(k, vec![1700.0, 0.0, 960.0, 0.0, 1700.0, 540.0, 0.0, 0.0, 1.0]);
            assert_eq!(fs.numbers("distortion_coefficients").unwrap(), vec![-0.2, 0.04, 0.0, 0.0, 0.0]);
            assert_eq!(fs.matrix("distortion_coefficients", 5, 1).unwrap().len(), 5);
            assert!(fs.get("nested").is_none());
            assert_eq!(fs.get("calibration_time"), Some(&Node::Text("Mon Jan 1".into())));
        }
        let yaml = FileStorage::parse(YAML, p).unwrap();
        assert_eq!(yaml.numbers("rvec").unwrap(), vec![1.5, -0.5, 0.25]);
        assert_eq!(yaml.numbers("image_width").unwrap(), vec![1920.0]);
    }

    #[test]
    fn plain_lists_read_as_numbers() {
        let xml = "<?xml version=\"1.0\"?>\n<opencv_storage>\n<rvec>1.759 0.467 -0.331 </rvec>\n<tvec>-525.9 45.4 986.7 </tvec>\n</opencv_storage>\n";
        let fs = FileStorage::parse(xml, Path::new("extr_CVLab1.xml")).unwrap();
        assert_eq!(fs.matrix("rvec", 3, 1).unwrap(), vec![1.759, 0.467, -0.331]);
        assert_eq!(fs.numbers("tvec").unwrap(), vec![-525.9, 45.4, 986.7]);
    }

    #[test]
    fn errors_name_the_file_and_the_node() {
        let p = Path::new("calibrations/intrinsic/intr_Camera1.xml");
        let cases = [
            (
                XML.replace("<cols>3</cols>", "<cols>4</cols>"),
                "camera_matrix: data holds 9 values for a 3x4 matrix",
            ),
            (XML.replace("9.6e+02", "nan"), "camera_matrix.data: must be finite"),
            (XML.replace("9.6e+02", "9.6e+0x"), "camera_matrix.data: `9.6e+0x` is not a number"),
            (XML.replace("<rows>3</rows>", ""), "camera_matrix.rows: element is missing"),
            (XML.replace("opencv_storage", "storage"), "expected an OpenCV FileStorage file"),
            (XML.replace("</camera_matrix>", ""), "intr_Camera1.xml: xml"),
            (YAML.replace("   rows: 3\n", ""), "camera_matrix.rows: is missing"),
            (
                XML.replace("<rows>3</rows>", "<rows>7194459321930525348</rows>"),
                "camera_matrix: a 7194459321930525348x3 matrix is too large",
            ),
            (format!("{YAML}broken: [ 1, 2\n"), "broken: flow sequence `[` is never closed"),
            (YAML.replace("rvec: [ 1.5,", "rvec: [ inf,"), "rvec: must be finite, got inf"),
        ];
        for (text, needle) in cases {
            let err = FileStorage::parse(&text, p).unwrap_err().to_string();
            assert!(err.contains("intr_Camera1.xml") && err.contains(needle), "{err} lacks {needle}");
        }
        let fs = FileStorage::parse(XML, p).unwrap();
        let err = fs.numbers("rvec").unwrap_err().to_string();
        assert!(err.contains("intr_Camera1.xml: rvec: node is missing"), "{err}");
        let err = fs.matrix("camera_matrix", 3, 4).unwrap_err().to_string();
        assert!(err.contains("camera_matrix: expected a 3x4 matrix, found 3x3"), "{err}");
        let err = fs.numbers("calibration_time").unwrap_err().to_string();
        assert!(err.contains("calibration_time: expected numbers"), "{err}");
        let words = FileStorage::parse(&YAML.replace("rvec: [ 1.5,", "rvec: [ x,"), p).unwrap();
        let err = words.numbers("rvec").unwrap_err().to_string();
        assert!(err.contains("rvec: expected numbers, found `x, -0.5, 0.25`"), "{err}");
    }

    #[test]
    fn arbitrary_text_never_panics() {
        for text in
            ["", "<", "%YAML:1.0\n  x", "a: [", "a: !!opencv-matrix\n  data: [1", ":", "<opencv_storage/>"]
        {
            let _ = FileStorage::parse(text, Path::new("x"));
        }
    }
}
