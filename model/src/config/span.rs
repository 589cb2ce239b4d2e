//! Locating keys in TOML text, so that every configuration error names a line and column.

use std::ops::Range;
use toml::de::{DeTable, DeValue};

/// One step of a key path: a table key or an array index.
#[derive(Clone, Debug, PartialEq)]
pub enum Seg {
    Key(String),
    Index(usize),
}

/// A dotted key path such as `track.gate[3].width`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct KeyPath(pub Vec<Seg>);

impl KeyPath {
    pub fn key(&self, k: &str) -> KeyPath {
        let mut p = self.clone();
        p.0.push(Seg::Key(k.to_string()));
        p
    }

    pub fn index(&self, i: usize) -> KeyPath {
        let mut p = self.clone();
        p.0.push(Seg::Index(i));
        p
    }
}

impl std::fmt::Display for KeyPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, s) in self.0.iter().enumerate() {
            match s {
                Seg::Key(k) if i == 0 => write!(f, "{k}")?,
                Seg::Key(k) => write!(f, ".{k}")?,
                Seg::Index(n) => write!(f, "[{n}]")?,
            }
        }
        Ok(())
    }
}

/// 1-based line and column of a byte offset.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map_or(offset, |nl| offset - nl - 1) + 1;
    (line, col)
}

/// Span of the value at `path` (or of the deepest existing prefix, e.g. the table a missing
/// key should be in).
pub fn locate(text: &str, path: &KeyPath) -> Option<Range<usize>> {
    let root = DeTable::parse(text).ok()?;
    let mut span = None;
    let mut table: Option<&DeTable> = Some(root.get_ref());
    let mut value: Option<&DeValue> = None;
    for seg in &path.0 {
        let next = match (seg, table, value) {
            (Seg::Key(k), Some(t), _) => t.get(k.as_str()),
            (Seg::Index(i), _, Some(DeValue::Array(a))) => a.get(*i),
            _ => None,
        };
        let Some(next) = next else { break };
        span = Some(next.span());
        value = Some(next.get_ref());
        table = match next.get_ref() {
            DeValue::Table(t) => Some(t),
            _ => None,
        };
    }
    span
}

/// The deepest key path whose key or value contains the byte range `target` (to name the
/// key of a parse error that only carries a span). Table headers' spans do not cover their
/// contents, so every entry is visited rather than descending by containment.
pub fn path_at(text: &str, target: &Range<usize>) -> KeyPath {
    let Ok(root) = DeTable::parse(text) else {
        return KeyPath::default();
    };
    let mut best: Option<(usize, KeyPath)> = None;
    let covers = |s: &Range<usize>| s.start <= target.start && target.end <= s.end.max(s.start + 1);
    let mut consider = |path: &KeyPath, s: Range<usize>| {
        if covers(&s) {
            let len = s.end - s.start;
            if best
                .as_ref()
                .is_none_or(|(l, p)| len < *l || (len == *l && path.0.len() > p.0.len()))
            {
                best = Some((len, path.clone()));
            }
        }
    };
    fn walk_value(v: &DeValue, path: &KeyPath, f: &mut dyn FnMut(&KeyPath, Range<usize>)) {
        match v {
            DeValue::Table(t) => walk_table(t, path, f),
            DeValue::Array(a) => {
                for (i, item) in a.iter().enumerate() {
                    let p = path.index(i);
                    f(&p, item.span());
                    walk_value(item.get_ref(), &p, f);
                }
            }
            _ => {}
        }
    }
    fn walk_table(t: &DeTable, path: &KeyPath, f: &mut dyn FnMut(&KeyPath, Range<usize>)) {
        for (k, v) in t.iter() {
            let p = path.key(k.get_ref());
            f(&p, k.span());
            f(&p, v.span());
            walk_value(v.get_ref(), &p, f);
        }
    }
    walk_table(root.get_ref(), &KeyPath::default(), &mut consider);
    best.map(|(_, p)| p).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOC: &str = "[a]\nx = 1\ny = [1, 2, 3]\n\n[[a.item]]\nname = \"p\"\nsize = 4\n";

    #[test]
    fn locates_nested_keys_and_array_items() {
        let p = KeyPath::default().key("a").key("y").index(2);
        let span = locate(DOC, &p).unwrap();
        assert_eq!(&DOC[span.clone()], "3");
        assert_eq!(line_col(DOC, span.start), (3, 12));
        let p = KeyPath::default().key("a").key("item").index(0).key("size");
        let span = locate(DOC, &p).unwrap();
        assert_eq!(line_col(DOC, span.start), (7, 8));
        assert_eq!(p.to_string(), "a.item[0].size");
    }

    #[test]
    fn finds_the_key_under_a_span() {
        let at = DOC.find("= 4").unwrap() + 2;
        let path = path_at(DOC, &(at..at + 1));
        assert_eq!(path.to_string(), "a.item[0].size");
    }
}
