//! A parser for the subset of YAML that OpenCV's `cv::FileStorage` writes (and
//! EasyMocap's own writer imitates):
//!
//! ```yaml
//! %YAML:1.0
//! ---
//! names:
//!    - "01"
//! K_01: !!opencv-matrix
//!    rows: 3
//!    cols: 3
//!    dt: d
//!    data: [ 1.1e+03, 0., 960., 0., 1.1e+03,
//!        540., 0., 0., 1. ]
//! H_01: 1080
//! ```
//!
//! Top-level entries are scalars, block sequences of scalars, flow sequences of scalars
//! (`[a, b]`, possibly over several lines) and `!!opencv-matrix` mappings. Anything else
//! (nested mappings, anchors, other tags, tabs as indentation) is an error with its line
//! number. Line-based and non-recursive: hostile input cannot recurse.

use std::collections::HashMap;

use super::CalibError;

/// Tag of an OpenCV matrix node.
const MATRIX_TAG: &str = "!!opencv-matrix";

/// One top-level value.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum YamlValue {
    Scalar(String),
    Sequence(Vec<String>),
    Matrix(OpenCvMatrix),
}

/// An `!!opencv-matrix`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct OpenCvMatrix {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

/// The top-level entries of a FileStorage document, in file order, with a key index
/// (documents may hold very many keys: lookups must not be linear).
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct FileStorage {
    entries: Vec<(String, YamlValue)>,
    index: HashMap<String, usize>,
}

impl FileStorage {
    pub fn get(&self, key: &str) -> Option<&YamlValue> {
        self.index.get(key).map(|&i| &self.entries[i].1)
    }

    /// Adds an entry; `false` (and no change) when the key exists.
    pub fn insert(&mut self, key: String, value: YamlValue) -> bool {
        if self.index.contains_key(&key) {
            return false;
        }
        self.index.insert(key.clone(), self.entries.len());
        self.entries.push((key, value));
        true
    }

    pub fn entries(&self) -> &[(String, YamlValue)] {
        &self.entries
    }

    pub fn into_entries(self) -> Vec<(String, YamlValue)> {
        self.entries
    }
}

/// A content line: 1-based number, indentation and text without comment.
#[derive(Clone, Copy)]
struct Line<'a> {
    number: usize,
    indent: usize,
    text: &'a str,
}

pub(crate) fn parse(file: &str, text: &str) -> Result<FileStorage, CalibError> {
    let lines = content_lines(file, text)?;
    let mut storage = FileStorage::default();
    let mut index = 0;
    while index < lines.len() {
        let line = lines[index];
        if line.indent != 0 {
            return Err(line_error(file, line.number, "unexpected indentation"));
        }
        let (key, rest) = split_key(file, line)?;
        index += 1;
        let block_end = lines[index..]
            .iter()
            .position(|l| l.indent == 0)
            .map_or(lines.len(), |offset| index + offset);
        let block = &lines[index..block_end];
        let value = if rest.is_empty() {
            block_sequence(file, line, block)?
        } else if let Some(after_tag) = rest.strip_prefix(MATRIX_TAG) {
            if !after_tag.trim().is_empty() {
                return Err(line_error(
                    file,
                    line.number,
                    "unexpected text after the matrix tag",
                ));
            }
            YamlValue::Matrix(matrix(file, line, block)?)
        } else if rest.starts_with('[') {
            let (items, used) = flow_sequence(file, line.number, rest, block)?;
            if used != block.len() {
                return Err(line_error(
                    file,
                    block[used].number,
                    "unexpected indented line",
                ));
            }
            YamlValue::Sequence(items)
        } else if rest.starts_with('{')
            || rest.starts_with('!')
            || rest.starts_with('&')
            || rest.starts_with('*')
        {
            return Err(line_error(
                file,
                line.number,
                "unsupported YAML construct (only scalars, sequences and !!opencv-matrix)",
            ));
        } else {
            if let Some(extra) = block.first() {
                return Err(line_error(file, extra.number, "unexpected indented line"));
            }
            YamlValue::Scalar(unquote(file, line.number, rest)?)
        };
        if !storage.insert(key.clone(), value) {
            return Err(line_error(
                file,
                line.number,
                format!("duplicate key '{key}'"),
            ));
        }
        index = block_end;
    }
    Ok(storage)
}

/// Lines with content, after the `%YAML` directive and `---`, comments removed, up to
/// a `...` document end.
fn content_lines<'a>(file: &str, text: &'a str) -> Result<Vec<Line<'a>>, CalibError> {
    let mut lines = Vec::new();
    let mut started = false;
    for (offset, raw) in text.lines().enumerate() {
        let number = offset + 1;
        let without_comment = strip_comment(raw).trim_end();
        let trimmed = without_comment.trim_start();
        if trimmed.is_empty() {
            continue;
        }
        let indentation = &without_comment[..without_comment.len() - trimmed.len()];
        if indentation.contains('\t') {
            return Err(line_error(
                file,
                number,
                "tabs are not allowed for indentation",
            ));
        }
        if trimmed.starts_with('%') && without_comment.starts_with('%') {
            if started {
                return Err(line_error(file, number, "directive after content"));
            }
            continue;
        }
        if trimmed == "---" {
            if started {
                return Err(line_error(
                    file,
                    number,
                    "only one YAML document is supported",
                ));
            }
            started = true;
            continue;
        }
        if trimmed == "..." {
            break;
        }
        started = true;
        lines.push(Line {
            number,
            indent: indentation.len(),
            text: trimmed,
        });
    }
    Ok(lines)
}

/// The line without a `#` comment (a `#` at the start or after whitespace, outside
/// quotes).
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    let mut previous_is_space = true;
    for (position, c) in line.char_indices() {
        match quote {
            Some(q) if c == q => quote = None,
            Some(_) => {}
            None if c == '"' || c == '\'' => quote = Some(c),
            None if c == '#' && previous_is_space => return &line[..position],
            None => {}
        }
        previous_is_space = c.is_whitespace();
    }
    line
}

/// `key: rest` of a mapping line; the key may be quoted.
fn split_key<'a>(file: &str, line: Line<'a>) -> Result<(String, &'a str), CalibError> {
    let text = line.text;
    let separator = text
        .char_indices()
        .find(|&(i, c)| c == ':' && text[i + 1..].chars().next().is_none_or(char::is_whitespace))
        .map(|(i, _)| i)
        .ok_or_else(|| line_error(file, line.number, "expected 'key: value'"))?;
    let key = unquote(file, line.number, text[..separator].trim())?;
    if key.is_empty() || text.starts_with('-') {
        return Err(line_error(file, line.number, "expected 'key: value'"));
    }
    Ok((key, text[separator + 1..].trim()))
}

/// The value of `key:` with nothing after it: a block sequence `- item` (or an empty
/// value when the block is empty).
fn block_sequence(file: &str, line: Line, block: &[Line]) -> Result<YamlValue, CalibError> {
    let Some(first) = block.first() else {
        return Ok(YamlValue::Scalar(String::new()));
    };
    let mut items = Vec::with_capacity(block.len());
    for item in block {
        if item.indent != first.indent {
            return Err(line_error(
                file,
                item.number,
                "inconsistent indentation in a sequence",
            ));
        }
        let value = item
            .text
            .strip_prefix('-')
            .filter(|rest| rest.is_empty() || rest.starts_with(' '))
            .ok_or_else(|| {
                line_error(
                    file,
                    item.number,
                    format!(
                        "expected '- item' under '{}' (nested mappings are not supported)",
                        line.text
                    ),
                )
            })?
            .trim();
        if value.starts_with('[') || value.starts_with('{') || value.starts_with('-') {
            return Err(line_error(
                file,
                item.number,
                "nested sequences are not supported",
            ));
        }
        items.push(unquote(file, item.number, value)?);
    }
    Ok(YamlValue::Sequence(items))
}

/// A flow sequence starting at `first` (`[ ...`), continued on the following lines of
/// `block` until `]`; returns the items and how many block lines it used.
fn flow_sequence(
    file: &str,
    number: usize,
    first: &str,
    block: &[Line],
) -> Result<(Vec<String>, usize), CalibError> {
    let mut text = first.to_owned();
    let mut used = 0;
    let mut closed = first.contains(']');
    while !closed {
        let Some(next) = block.get(used) else {
            return Err(line_error(file, number, "unterminated '[' sequence"));
        };
        closed = next.text.contains(']');
        text.push(' ');
        text.push_str(next.text);
        used += 1;
    }
    let close = text.find(']').unwrap_or(text.len());
    if !text[close + 1..].trim().is_empty() {
        return Err(line_error(file, number, "unexpected text after ']'"));
    }
    let inner = &text[1..close];
    if inner.contains('[') || inner.contains('{') {
        return Err(line_error(
            file,
            number,
            "nested sequences are not supported",
        ));
    }
    let items = if inner.trim().is_empty() {
        Vec::new()
    } else {
        inner
            .split(',')
            .map(|item| unquote(file, number, item.trim()))
            .collect::<Result<_, _>>()?
    };
    Ok((items, used))
}

/// The `rows`, `cols`, `dt`, `data` mapping of an `!!opencv-matrix`.
fn matrix(file: &str, line: Line, block: &[Line]) -> Result<OpenCvMatrix, CalibError> {
    let (mut rows, mut cols, mut data) = (None, None, None);
    let mut index = 0;
    while index < block.len() {
        let entry = block[index];
        let (key, rest) = split_key(file, entry)?;
        index += 1;
        match key.as_str() {
            "rows" => rows = Some(dimension(file, entry.number, rest)?),
            "cols" => cols = Some(dimension(file, entry.number, rest)?),
            "dt" => {}
            "data" => {
                if !rest.starts_with('[') {
                    return Err(line_error(
                        file,
                        entry.number,
                        "matrix data must be a '[ ... ]' sequence",
                    ));
                }
                let (items, used) = flow_sequence(file, entry.number, rest, &block[index..])?;
                index += used;
                let numbers = items
                    .iter()
                    .map(|item| {
                        parse_number(item).ok_or_else(|| {
                            line_error(file, entry.number, format!("'{item}' is not a number"))
                        })
                    })
                    .collect::<Result<Vec<f64>, _>>()?;
                data = Some(numbers);
            }
            other => {
                return Err(line_error(
                    file,
                    entry.number,
                    format!("unexpected matrix key '{other}'"),
                ))
            }
        }
    }
    let missing = |what: &str| line_error(file, line.number, format!("matrix without '{what}'"));
    let (rows, cols, data) = (
        rows.ok_or_else(|| missing("rows"))?,
        cols.ok_or_else(|| missing("cols"))?,
        data.ok_or_else(|| missing("data"))?,
    );
    if rows.checked_mul(cols) != Some(data.len()) {
        return Err(line_error(
            file,
            line.number,
            format!("matrix of {rows}x{cols} has {} values", data.len()),
        ));
    }
    Ok(OpenCvMatrix { rows, cols, data })
}

fn dimension(file: &str, number: usize, text: &str) -> Result<usize, CalibError> {
    text.trim()
        .parse()
        .map_err(|_| line_error(file, number, format!("'{text}' is not a matrix dimension")))
}

/// A YAML number, including `.nan` / `.inf` (rejected later as non-finite).
pub(crate) fn parse_number(text: &str) -> Option<f64> {
    let text = text.trim();
    match text.to_ascii_lowercase().as_str() {
        ".nan" => Some(f64::NAN),
        ".inf" | "+.inf" => Some(f64::INFINITY),
        "-.inf" => Some(f64::NEG_INFINITY),
        _ => text.parse().ok(),
    }
}

/// A scalar's text: `"..."` (with `\"` and `\\`), `'...'` (with `''`) or plain.
fn unquote(file: &str, number: usize, text: &str) -> Result<String, CalibError> {
    let unterminated = || line_error(file, number, "unterminated quoted string");
    if let Some(inner) = text.strip_prefix('"') {
        let inner = inner.strip_suffix('"').ok_or_else(unterminated)?;
        return Ok(inner.replace("\\\"", "\"").replace("\\\\", "\\"));
    }
    if let Some(inner) = text.strip_prefix('\'') {
        let inner = inner.strip_suffix('\'').ok_or_else(unterminated)?;
        return Ok(inner.replace("''", "'"));
    }
    Ok(text.to_owned())
}

fn line_error(file: &str, number: usize, message: impl Into<String>) -> CalibError {
    CalibError::syntax(file, format!("line {number}: {}", message.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "%YAML:1.0\r\n---\r\nnames:\r\n   - \"01\"\r\n   - '02'\r\nK_01: !!opencv-matrix\r\n   rows: 2\r\n   cols: 2\r\n   dt: d\r\n   data: [ 1., 2.5e+00,\r\n       -3, 4. ]\r\nH_01: 1080 # rows\r\nlist: [ a, \"b # not a comment\" ]\r\n";

    #[test]
    fn parses_the_file_storage_subset() {
        let storage = parse("intri.yml", SAMPLE).unwrap();
        assert_eq!(
            storage.get("names"),
            Some(&YamlValue::Sequence(vec!["01".into(), "02".into()]))
        );
        assert_eq!(
            storage.get("K_01"),
            Some(&YamlValue::Matrix(OpenCvMatrix {
                rows: 2,
                cols: 2,
                data: vec![1.0, 2.5, -3.0, 4.0]
            }))
        );
        assert_eq!(storage.get("H_01"), Some(&YamlValue::Scalar("1080".into())));
        assert_eq!(
            storage.get("list"),
            Some(&YamlValue::Sequence(vec![
                "a".into(),
                "b # not a comment".into()
            ]))
        );
    }

    #[test]
    fn large_documents_parse_in_linear_time() {
        // Quadratic key lookups or sequence scans would take minutes here.
        const KEYS: usize = 100_000;
        let many_keys: String = (0..KEYS).map(|i| format!("k{i}: {i}\n")).collect();
        let storage = parse("big.yml", &many_keys).unwrap();
        assert_eq!(storage.entries().len(), KEYS);
        assert_eq!(
            storage.get("k99999"),
            Some(&YamlValue::Scalar("99999".into()))
        );
        let unterminated = format!("a: [ 1,\n{}", "  2,\n".repeat(KEYS));
        assert!(parse("big.yml", &unterminated).is_err());
    }

    #[test]
    fn rejects_what_it_does_not_understand_with_line_numbers() {
        let cases = [
            ("a: 1\na: 2\n", "line 2"),
            (
                "K: !!opencv-matrix\n  rows: 2\n  cols: 2\n  data: [1, 2, 3]\n",
                "has 3 values",
            ),
            (
                "K: !!opencv-matrix\n  rows: 1\n  cols: 1\n  data: [1\n",
                "unterminated",
            ),
            ("a:\n  b: 1\n", "nested mappings"),
            ("a: {b: 1}\n", "unsupported"),
            ("a: &x 1\n", "unsupported"),
            ("  a: 1\n", "indentation"),
            ("a:\n\t- 1\n", "tabs"),
            ("a: \"open\n", "unterminated"),
            (
                "K: !!opencv-matrix\n  rows: 99999999999999999999\n",
                "dimension",
            ),
            (
                "K: !!opencv-matrix\n  rows: 4294967296\n  cols: 4294967296\n  data: []\n",
                "values",
            ),
            ("---\na: 1\n---\nb: 2\n", "one YAML document"),
            ("just text\n", "key: value"),
        ];
        for (text, expected) in cases {
            let err = parse("x.yml", text).unwrap_err().to_string();
            assert!(err.contains(expected), "{text:?}: {err}");
        }
    }
}
