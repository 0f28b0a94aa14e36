//! A streaming scanner for the big nuScenes tables (`sample_data`, `ego_pose`,
//! `sample_annotation`): reads the file in fixed-size chunks (so memory does not grow with the
//! file), and parses one row object at a time into a row that borrows from the chunk.
//!
//! It accepts a subset of what the serde_json path in the parent module accepts, and gives the
//! same values for it: a JSON array of objects whose known fields have the expected types,
//! every string plain ASCII without escapes, every number in the strict JSON grammar. Anything
//! else (a syntax error, an escape, a duplicate field, a truncated file, a number that might
//! overflow) makes it *decline*, and the caller hands the whole load to the serde_json path,
//! which then either loads the same data or reports the problem with its file, line and
//! column. So this module never has to word an error.
//!
//! Tokens are kept as `u128`: a nuScenes token is 32 lower-case hex digits (16 bytes). A token
//! of any other form declines (the slow path takes it).

use std::fs::File;
use std::io::Read;
use std::path::Path;

/// Why the scanner stopped: the chunk ended inside the current step (read more and retry it),
/// or the input is outside the fast path's subset.
#[derive(Debug)]
pub(super) enum Stop {
    Incomplete,
    Decline(&'static str),
}

pub(super) type Scan<T> = Result<T, Stop>;

/// The token of an empty link (`prev` / `next` = `""`). The all-`f` token declines so that the
/// value stays free.
pub(super) const NO_TOKEN: u128 = u128::MAX;

/// Deepest nesting of an ignored value (serde_json's own limit is 128).
const MAX_DEPTH: usize = 100;

/// Chunk size of the reads.
const CHUNK: usize = 1 << 17;

/// Byte classes inside a string: 0 plain, 1 the closing quote, 2 anything the fast path
/// declines (backslash, control characters, non-ASCII).
static STRING_CLASS: [u8; 256] = {
    let mut t = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        t[i] = if i == b'"' as usize {
            1
        } else if i == b'\\' as usize || i < 0x20 || i >= 0x80 {
            2
        } else {
            0
        };
        i += 1;
    }
    t
};

/// A position in a chunk.
pub(super) struct Cursor<'a> {
    b: &'a [u8],
    i: usize,
}

impl<'a> Cursor<'a> {
    #[cfg(test)]
    fn new(b: &'a [u8]) -> Self {
        Cursor { b, i: 0 }
    }

    #[inline]
    fn peek(&self) -> Scan<u8> {
        self.b.get(self.i).copied().ok_or(Stop::Incomplete)
    }

    /// Skip JSON whitespace; the next byte (not consumed).
    #[inline]
    fn ws(&mut self) -> Scan<u8> {
        loop {
            let c = self.peek()?;
            if matches!(c, b' ' | b'\n' | b'\r' | b'\t') {
                self.i += 1;
            } else {
                return Ok(c);
            }
        }
    }

    #[inline]
    fn eat(&mut self, c: u8, why: &'static str) -> Scan<()> {
        if self.ws()? == c {
            self.i += 1;
            Ok(())
        } else {
            Err(Stop::Decline(why))
        }
    }

    /// A string's bytes (the cursor is on its opening quote).
    #[inline]
    pub(super) fn string(&mut self) -> Scan<&'a [u8]> {
        if self.ws()? != b'"' {
            return Err(Stop::Decline("a string was expected"));
        }
        let start = self.i + 1;
        let mut j = start;
        // Sixteen bytes at a time while they are plain.
        while let Some(w) = self.b.get(j..j + 16) {
            let m = special16(w);
            if m == 0 {
                j += 16;
                continue;
            }
            j += m.trailing_zeros() as usize;
            break;
        }
        loop {
            let c = *self.b.get(j).ok_or(Stop::Incomplete)?;
            match STRING_CLASS[c as usize] {
                0 => j += 1,
                1 => {
                    self.i = j + 1;
                    return Ok(&self.b[start..j]);
                }
                _ => {
                    return Err(Stop::Decline(
                        "a string with an escape, control or non-ASCII byte",
                    ));
                }
            }
        }
    }

    /// A token: 32 lower-case hex digits.
    #[inline]
    pub(super) fn token(&mut self) -> Scan<u128> {
        if self.ws()? == b'"'
            && let Some(t) = self.b.get(self.i + 1..self.i + 34)
            && t[32] == b'"'
            && let Some(v) = hex_token(&t[..32])
        {
            self.i += 34;
            return Ok(v);
        }
        let s = self.string()?;
        hex_token(s).ok_or(Stop::Decline(
            "a token that is not 32 lower-case hex digits",
        ))
    }

    /// Any string, checked but not kept.
    #[inline]
    pub(super) fn any_string(&mut self) -> Scan<()> {
        self.string().map(|_| ())
    }

    /// `true` or `false`.
    pub(super) fn boolean(&mut self) -> Scan<bool> {
        let c = self.ws()?;
        let (lit, v): (&[u8], bool) = match c {
            b't' => (b"true", true),
            b'f' => (b"false", false),
            _ => return Err(Stop::Decline("a boolean was expected")),
        };
        self.literal(lit)?;
        Ok(v)
    }

    fn literal(&mut self, lit: &[u8]) -> Scan<()> {
        let end = self.i + lit.len();
        if end >= self.b.len() {
            // The byte after the literal must be seen too (serde_json reads `truex` as an error).
            return Err(Stop::Incomplete);
        }
        if &self.b[self.i..end] != lit || self.b[end].is_ascii_alphanumeric() {
            return Err(Stop::Decline("a malformed literal"));
        }
        self.i = end;
        Ok(())
    }

    /// A number in the strict JSON grammar; its bytes. Declines a number that might not be
    /// finite as an `f64` (more than 300 decimal orders of magnitude), so that an accepted
    /// number never overflows.
    #[inline]
    fn number(&mut self) -> Scan<&'a [u8]> {
        self.ws()?;
        let b = self.b;
        let start = self.i;
        let mut j = start;
        let at = |j: usize| b.get(j).copied().ok_or(Stop::Incomplete);
        if at(j)? == b'-' {
            j += 1;
        }
        let int_start = j;
        match at(j)? {
            b'0' => j += 1,
            b'1'..=b'9' => j = digits_end(b, j + 1)?,
            _ => return Err(Stop::Decline("a number was expected")),
        }
        let int_digits = j - int_start;
        if at(j)? == b'.' {
            j += 1;
            if !at(j)?.is_ascii_digit() {
                return Err(Stop::Decline("a malformed number"));
            }
            j = digits_end(b, j + 1)?;
        }
        let mut exp: i64 = 0;
        if matches!(at(j)?, b'e' | b'E') {
            j += 1;
            let neg = match at(j)? {
                b'-' => {
                    j += 1;
                    true
                }
                b'+' => {
                    j += 1;
                    false
                }
                _ => false,
            };
            if !at(j)?.is_ascii_digit() {
                return Err(Stop::Decline("a malformed number"));
            }
            while at(j)?.is_ascii_digit() {
                exp = (exp * 10 + i64::from(b[j] - b'0')).min(1 << 40);
                j += 1;
            }
            if neg {
                exp = -exp;
            }
        }
        if int_digits as i64 + exp > 300 || int_digits > 300 {
            return Err(Stop::Decline("a number that may overflow"));
        }
        // A number must end at a delimiter (serde_json: `1x` is an error).
        if at(j)?.is_ascii_alphanumeric() || matches!(at(j)?, b'.' | b'-' | b'+') {
            return Err(Stop::Decline("a malformed number"));
        }
        self.i = j;
        Ok(&b[start..j])
    }

    /// An integer that fits an `i64` (no fraction, no exponent, not `-0`).
    pub(super) fn int(&mut self) -> Scan<i64> {
        let s = self.number()?;
        let (neg, digits) = match s.split_first() {
            Some((b'-', d)) => (true, d),
            _ => (false, s),
        };
        let mut v: i64 = 0;
        for &d in digits {
            if !d.is_ascii_digit() {
                return Err(Stop::Decline("an integer was expected"));
            }
            v = v
                .checked_mul(10)
                .and_then(|v| v.checked_add(i64::from(d - b'0')))
                .ok_or(Stop::Decline("an integer outside the i64 range"))?;
        }
        if neg && v == 0 {
            return Err(Stop::Decline("a negative zero integer"));
        }
        Ok(if neg { -v } else { v })
    }

    /// An array of exactly `N` numbers, checked; its bytes (from `[` to `]`), to be parsed by
    /// [`parse_f64s`] only when the row is used.
    pub(super) fn f64_array<const N: usize>(&mut self) -> Scan<&'a [u8]> {
        if self.ws()? != b'[' {
            return Err(Stop::Decline("an array was expected"));
        }
        let start = self.i;
        self.i += 1;
        for k in 0..N {
            if k > 0 {
                self.eat(b',', "an array of the wrong length")?;
            }
            self.number()?;
        }
        self.eat(b']', "an array of the wrong length")?;
        Ok(&self.b[start..self.i])
    }

    /// An array of exactly `N` numbers, parsed.
    #[inline]
    pub(super) fn f64_values<const N: usize>(&mut self) -> Scan<[f64; N]> {
        if self.ws()? != b'[' {
            return Err(Stop::Decline("an array was expected"));
        }
        self.i += 1;
        let mut out = [0.0; N];
        for (k, slot) in out.iter_mut().enumerate() {
            if k > 0 {
                self.eat(b',', "an array of the wrong length")?;
            }
            *slot = parse_f64(self.number()?);
        }
        self.eat(b']', "an array of the wrong length")?;
        Ok(out)
    }

    /// Skip any JSON value, checking it.
    pub(super) fn skip_value(&mut self, depth: usize) -> Scan<()> {
        if depth > MAX_DEPTH {
            return Err(Stop::Decline("nesting too deep"));
        }
        match self.ws()? {
            b'"' => self.any_string(),
            b't' => self.literal(b"true"),
            b'f' => self.literal(b"false"),
            b'n' => self.literal(b"null"),
            b'[' => {
                self.i += 1;
                if self.ws()? == b']' {
                    self.i += 1;
                    return Ok(());
                }
                loop {
                    self.skip_value(depth + 1)?;
                    match self.ws()? {
                        b',' => self.i += 1,
                        b']' => {
                            self.i += 1;
                            return Ok(());
                        }
                        _ => return Err(Stop::Decline("a malformed array")),
                    }
                }
            }
            b'{' => self.object(|c, _| c.skip_value(depth + 1)),
            _ => self.number().map(|_| ()),
        }
    }

    /// An object whose keys are expected in the order of `keys` (each with its quotes, e.g.
    /// `b"\"token\""`): `on_field(cursor, k)` reads each field's value, `k` the key's index
    /// in `keys` or `usize::MAX` for any other key. A key where its place in `keys` says is
    /// matched by one comparison; others are read and looked up.
    #[inline]
    pub(super) fn object_keyed(
        &mut self,
        keys: &[&[u8]],
        mut on_field: impl FnMut(&mut Self, usize) -> Scan<()>,
    ) -> Scan<()> {
        self.eat(b'{', "an object was expected")?;
        if self.ws()? == b'}' {
            self.i += 1;
            return Ok(());
        }
        let mut next = 0;
        loop {
            self.ws()?;
            let k = match keys.get(next) {
                Some(&k) if self.b.get(self.i..self.i + k.len()) == Some(k) => {
                    self.i += k.len();
                    next
                }
                _ => {
                    let key = self.string()?;
                    keys.iter()
                        .position(|k| &k[1..k.len() - 1] == key)
                        .unwrap_or(usize::MAX)
                }
            };
            next = if k == usize::MAX { next + 1 } else { k + 1 };
            self.eat(b':', "a malformed object")?;
            on_field(self, k)?;
            match self.ws()? {
                b',' => self.i += 1,
                b'}' => {
                    self.i += 1;
                    return Ok(());
                }
                _ => return Err(Stop::Decline("a malformed object")),
            }
        }
    }

    /// An object: `on_field(cursor, key)` reads each field's value.
    #[inline]
    pub(super) fn object(
        &mut self,
        mut on_field: impl FnMut(&mut Self, &'a [u8]) -> Scan<()>,
    ) -> Scan<()> {
        self.eat(b'{', "an object was expected")?;
        if self.ws()? == b'}' {
            self.i += 1;
            return Ok(());
        }
        loop {
            let key = self.string()?;
            self.eat(b':', "a malformed object")?;
            on_field(self, key)?;
            match self.ws()? {
                b',' => self.i += 1,
                b'}' => {
                    self.i += 1;
                    return Ok(());
                }
                _ => return Err(Stop::Decline("a malformed object")),
            }
        }
    }
}

const ONES: u64 = 0x0101_0101_0101_0101;
const HIGH: u64 = 0x8080_8080_8080_8080;

/// The eight bytes at `j`, little-endian, if there are eight.
#[inline]
fn word(b: &[u8], j: usize) -> Option<u64> {
    let w: [u8; 8] = b.get(j..j + 8)?.try_into().ok()?;
    Some(u64::from_le_bytes(w))
}

/// High bit set in the bytes of `w` that are a quote, a backslash, a control character or
/// non-ASCII. Only the lowest flagged byte is exact (borrows may flag bytes above it), which
/// is all that is used.
#[inline]
fn string_special(w: u64) -> u64 {
    let zero = |v: u64| v.wrapping_sub(ONES) & !v;
    let quote = zero(w ^ (ONES * u64::from(b'"')));
    let backslash = zero(w ^ (ONES * u64::from(b'\\')));
    let control = w.wrapping_sub(ONES * 0x20) & !w;
    (quote | backslash | control | w) & HIGH
}

/// Bit `k` set where byte `k` of `w` (16 bytes) is a quote, a backslash, a control character
/// or non-ASCII (only the lowest set bit is exact).
#[inline]
fn special16(w: &[u8]) -> u32 {
    let lo = word(w, 0).map_or(HIGH, string_special);
    if lo != 0 {
        return 1 << (lo.trailing_zeros() / 8);
    }
    let hi = word(w, 8).map_or(HIGH, string_special);
    if hi != 0 {
        1 << (8 + hi.trailing_zeros() / 8)
    } else {
        0
    }
}

/// High bit set in the bytes of `w` that are not ASCII digits (lowest flagged byte exact).
#[inline]
fn non_digits(w: u64) -> u64 {
    // Digits become 0..=9; + 0x76 sets the high bit of the others (or they have it already).
    let x = w ^ (ONES * 0x30);
    (x | x.wrapping_add(ONES * 0x76)) & HIGH
}

/// The end of the run of digits that starts at `j`.
#[inline]
fn digits_end(b: &[u8], mut j: usize) -> Scan<usize> {
    // Sixteen bytes without a loop (most numbers of the tables end within them).
    if let (Some(w0), Some(w1)) = (word(b, j), word(b, j + 8)) {
        let m = u128::from(non_digits(w0)) | (u128::from(non_digits(w1)) << 64);
        if m != 0 {
            return Ok(j + (m.trailing_zeros() / 8) as usize);
        }
        j += 16;
    }
    while let Some(w) = word(b, j) {
        let m = non_digits(w);
        if m != 0 {
            return Ok(j + (m.trailing_zeros() / 8) as usize);
        }
        j += 8;
    }
    loop {
        match b.get(j) {
            Some(c) if c.is_ascii_digit() => j += 1,
            Some(_) => return Ok(j),
            None => return Err(Stop::Incomplete),
        }
    }
}

/// 32 lower-case hex digits as a `u128` (not [`NO_TOKEN`]).
#[inline]
pub(super) fn hex_token(s: &[u8]) -> Option<u128> {
    let s: &[u8; 32] = s.try_into().ok()?;
    let mut v: u128 = 0;
    for k in 0..4 {
        let w: [u8; 8] = s[8 * k..8 * k + 8].try_into().ok()?;
        v = (v << 32) | u128::from(hex8(u64::from_le_bytes(w))?);
    }
    (v != NO_TOKEN).then_some(v)
}

/// Eight lower-case hex digits (the first in the lowest byte of `x`) as their value, eight
/// bytes at a time.
#[inline]
fn hex8(x: u64) -> Option<u32> {
    // Per byte, below 0x80: the high bit of (x + 0x80 - lo) & !(x + 0x7F - hi) says lo..=hi.
    let in_range = |lo: u64, hi: u64| {
        x.wrapping_add(ONES * (0x80 - lo)) & !x.wrapping_add(ONES * (0x7F - hi)) & HIGH
    };
    let valid = in_range(0x30, 0x39) | in_range(0x61, 0x66);
    if valid != HIGH || x & HIGH != 0 {
        return None;
    }
    // '0'..='9' have the low nibble of their value, 'a'..='f' that minus 9 and bit 6 set.
    let n = (x & (ONES * 0x0F)) + ((x >> 6) & ONES) * 9;
    // Pairs of nibbles into bytes (first digit high), then the four bytes in digit order.
    let pairs = ((n & 0x000F_000F_000F_000F) << 4) | ((n >> 8) & 0x000F_000F_000F_000F);
    let quads = (pairs | (pairs >> 8)) & 0x0000_FFFF_0000_FFFF;
    let le = ((quads | (quads >> 16)) & 0xFFFF_FFFF) as u32;
    Some(le.swap_bytes())
}

/// Hex token of a string field read by the serde path (`None`: not a plain token).
pub(super) fn token_of(s: &str) -> Option<u128> {
    hex_token(s.as_bytes())
}

/// Parse the numbers of an array checked by [`Cursor::f64_array`].
pub(super) fn parse_f64s<const N: usize>(array: &[u8]) -> [f64; N] {
    let mut out = [0.0; N];
    let inner = &array[1..array.len() - 1];
    for (slot, part) in out.iter_mut().zip(inner.split(|&b| b == b',')) {
        *slot = parse_f64(part.trim_ascii());
    }
    out
}

/// Powers of ten that are exact in an `f64`.
const POW10: [f64; 23] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18, 1e19, 1e20, 1e21, 1e22,
];

/// A number checked by [`Cursor::number`], correctly rounded (as serde_json's
/// `float_roundtrip` and the standard library both round). A decimal without exponent whose
/// digits fit 2^53 and with at most 22 after the point is one exact division (Clinger's fast
/// path); anything else goes to the standard library.
#[inline]
fn parse_f64(s: &[u8]) -> f64 {
    let (neg, digits) = match s.split_first() {
        Some((b'-', d)) => (true, d),
        _ => (false, s),
    };
    let mut m: u64 = 0;
    let mut frac: Option<usize> = None;
    let mut n = 0;
    let mut simple = digits.len() <= 20;
    if simple {
        for (k, &c) in digits.iter().enumerate() {
            if c == b'.' {
                frac = Some(digits.len() - k - 1);
            } else if c.is_ascii_digit() {
                m = m * 10 + u64::from(c - b'0');
                n += 1;
            } else {
                simple = false;
                break;
            }
        }
    }
    let frac = frac.unwrap_or(0);
    if simple && n <= 19 && m <= 1 << 53 && frac < POW10.len() {
        let v = m as f64 / POW10[frac];
        return if neg { -v } else { v };
    }
    std::str::from_utf8(s)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(f64::NAN)
}

/// One table's row type: how to parse one row object.
pub(super) trait Table {
    type Row<'a>;
    fn parse<'a>(c: &mut Cursor<'a>) -> Scan<Self::Row<'a>>;
}

/// A byte range of a table whose rows one thread reads: the rows that start in
/// `start..end` (`end: None`: to the end of the array).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Part {
    /// 0 for the first part (which reads the byte-order mark and `[`), else the offset of a
    /// row's `{`.
    pub(super) start: u64,
    pub(super) end: Option<u64>,
}

/// Smallest table that is split into parts.
const MIN_SPLIT_BYTES: u64 = 256 << 10;

/// Cut the table at `path` into at most `n` parts of about equal size, each cut at what looks
/// like the start of a row (`}` `,` `{` with whitespace between). The look can be wrong (the
/// bytes could lie inside a string, or in a nested value): [`for_each_row_in`] checks that the
/// rows of each part end exactly where the next part starts, and declines otherwise.
pub(super) fn split(path: &Path, n: usize) -> Result<Vec<Part>, &'static str> {
    let len = std::fs::metadata(path)
        .map_err(|_| "cannot open a table")?
        .len();
    let mut cuts: Vec<u64> = Vec::new();
    if n > 1 && len >= MIN_SPLIT_BYTES {
        let mut file = File::open(path).map_err(|_| "cannot open a table")?;
        let mut window = vec![0u8; 1 << 16];
        for p in 1..n as u64 {
            let at = len * p / n as u64;
            if cuts.last().is_some_and(|&c| c >= at) {
                continue;
            }
            std::io::Seek::seek(&mut file, std::io::SeekFrom::Start(at))
                .map_err(|_| "a read error")?;
            let mut got = 0;
            while got < window.len() {
                match file.read(&mut window[got..]) {
                    Ok(0) => break,
                    Ok(k) => got += k,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(_) => return Err("a read error"),
                }
            }
            if let Some(off) = row_start_after_brace(&window[..got]) {
                cuts.push(at + off as u64);
            }
        }
    }
    let mut parts = Vec::with_capacity(cuts.len() + 1);
    let mut start = 0;
    for &c in &cuts {
        parts.push(Part {
            start,
            end: Some(c),
        });
        start = c;
    }
    parts.push(Part { start, end: None });
    Ok(parts)
}

/// Offset of the `{` of the first `}` ws `,` ws `{` in `w`.
fn row_start_after_brace(w: &[u8]) -> Option<usize> {
    let is_ws = |c: u8| matches!(c, b' ' | b'\n' | b'\r' | b'\t');
    let mut i = 0;
    while i < w.len() {
        if w[i] == b'}' {
            let mut j = i + 1;
            while j < w.len() && is_ws(w[j]) {
                j += 1;
            }
            if j < w.len() && w[j] == b',' {
                j += 1;
                while j < w.len() && is_ws(w[j]) {
                    j += 1;
                }
                if j < w.len() && w[j] == b'{' {
                    return Some(j);
                }
            }
        }
        i += 1;
    }
    None
}

/// Stream all rows of the table at `path` through `on_row` (one part).
#[cfg(test)]
pub(super) fn for_each_row<T: Table>(
    path: &Path,
    on_row: impl FnMut(T::Row<'_>) -> Result<(), &'static str>,
) -> Result<(), &'static str> {
    for_each_row_in::<T>(
        path,
        Part {
            start: 0,
            end: None,
        },
        on_row,
    )
}

/// Stream the rows of one part of the table at `path` through `on_row`. `Err` is a reason
/// to decline (or the reason `on_row` gave).
pub(super) fn for_each_row_in<T: Table>(
    path: &Path,
    part: Part,
    mut on_row: impl FnMut(T::Row<'_>) -> Result<(), &'static str>,
) -> Result<(), &'static str> {
    let mut file = File::open(path).map_err(|_| "cannot open a table")?;
    if part.start > 0 {
        std::io::Seek::seek(&mut file, std::io::SeekFrom::Start(part.start))
            .map_err(|_| "a read error")?;
    }
    let mut buf = vec![0u8; CHUNK];
    let mut len = 0;
    let mut eof = false;
    let mut pos = 0;
    // File offset of buf[0].
    let mut base = part.start;
    // Refill: keep the unparsed tail, read until the buffer is full or the file ends.
    let mut refill =
        |buf: &mut Vec<u8>, len: &mut usize, pos: &mut usize, base: &mut u64, eof: &mut bool| {
            if *eof {
                return Err("a truncated table");
            }
            buf.copy_within(*pos..*len, 0);
            *len -= *pos;
            *base += *pos as u64;
            *pos = 0;
            if *len == buf.len() {
                // One step is longer than the buffer: grow it.
                buf.resize(buf.len() * 2, 0);
            }
            while *len < buf.len() {
                match file.read(&mut buf[*len..]) {
                    Ok(0) => {
                        *eof = true;
                        break;
                    }
                    Ok(n) => *len += n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(_) => return Err("a read error"),
                }
            }
            Ok(())
        };
    refill(&mut buf, &mut len, &mut pos, &mut base, &mut eof)?;
    // Steps, each retried from its start after a refill when the chunk ends inside it:
    // 0 `[` (first part), 1 first row or `]`, 2 `,` + row or `]`, 3 trailing whitespace,
    // 4 a row at the part's start (later parts), 5 done (the next part's start reached).
    let mut step = if part.start == 0 {
        if buf[..len].starts_with(b"\xEF\xBB\xBF") {
            pos = 3;
        } else if buf[..len].starts_with(b"\xFF\xFE") || buf[..len].starts_with(b"\xFE\xFF") {
            return Err("a UTF-16 byte-order mark");
        }
        0
    } else {
        4
    };
    loop {
        let mut c = Cursor {
            b: &buf[..len],
            i: pos,
        };
        let r: Scan<usize> = (|| match step {
            0 => {
                c.eat(b'[', "a table that is not a JSON array")?;
                Ok(1)
            }
            1 | 2 => {
                if c.ws()? == b']' {
                    if part.end.is_some() {
                        return Err(Stop::Decline("a part that ends before the next one starts"));
                    }
                    c.i += 1;
                    return Ok(3);
                }
                if step == 2 {
                    c.eat(b',', "a malformed array")?;
                    c.ws()?;
                    if let Some(end) = part.end {
                        let at = base + c.i as u64;
                        if at == end {
                            return Ok(5);
                        }
                        if at > end {
                            return Err(Stop::Decline("a part cut inside a row"));
                        }
                    }
                }
                let row = T::parse(&mut c)?;
                on_row(row).map_err(Stop::Decline)?;
                Ok(2)
            }
            4 => {
                let row = T::parse(&mut c)?;
                on_row(row).map_err(Stop::Decline)?;
                Ok(2)
            }
            _ => match c.ws() {
                Ok(_) => Err(Stop::Decline("trailing characters after the array")),
                Err(e) => Err(e),
            },
        })();
        match r {
            Ok(5) => return Ok(()),
            Ok(next) => {
                pos = c.i;
                step = next;
            }
            Err(Stop::Incomplete) if step == 3 && eof => return Ok(()),
            Err(Stop::Incomplete) => {
                if step == 3 {
                    pos = len;
                }
                refill(&mut buf, &mut len, &mut pos, &mut base, &mut eof)?;
            }
            Err(Stop::Decline(why)) => return Err(why),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Pair;
    struct PairRow {
        token: u128,
        xy: [f64; 2],
    }
    impl Table for Pair {
        type Row<'a> = PairRow;
        fn parse<'a>(c: &mut Cursor<'a>) -> Scan<PairRow> {
            let (mut token, mut xy) = (None, None);
            c.object(|c, key| match key {
                b"token" if token.is_none() => c.token().map(|t| token = Some(t)),
                b"xy" if xy.is_none() => c.f64_array::<2>().map(|a| xy = Some(parse_f64s(a))),
                b"token" | b"xy" => Err(Stop::Decline("duplicate")),
                _ => c.skip_value(0),
            })?;
            Ok(PairRow {
                token: token.ok_or(Stop::Decline("missing"))?,
                xy: xy.ok_or(Stop::Decline("missing"))?,
            })
        }
    }

    fn rows(text: &[u8]) -> Result<Vec<(u128, [f64; 2])>, &'static str> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        std::fs::write(&p, text).unwrap();
        let mut out = Vec::new();
        for_each_row::<Pair>(&p, |r| {
            out.push((r.token, r.xy));
            Ok(())
        })?;
        Ok(out)
    }

    const T1: &str = "0123456789abcdef0123456789abcdef";

    #[test]
    fn reads_rows_and_skips_unknown_fields() {
        let text = format!(
            "\u{feff} [ {{\"a\": {{\"b\": [1, -2.5e3, null, true, false, \"x\"]}}, \"token\": \"{T1}\", \"xy\": [1, -0.5]}} ,\n{{\"xy\":[0.1,2E2],\"token\":\"{T1}\"}}]\n "
        );
        let r = rows(text.as_bytes()).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].0, 0x0123456789abcdef0123456789abcdef);
        assert_eq!(r[0].1, [1.0, -0.5]);
        assert_eq!(r[1].1, [0.1, 200.0]);
        assert!(rows(b"[]").unwrap().is_empty());
        assert!(rows(b" [ ] ").unwrap().is_empty());
    }

    #[test]
    fn declines_what_the_fast_path_does_not_take() {
        let ok = format!("{{\"token\": \"{T1}\", \"xy\": [1, 2]}}");
        let cases = [
            format!("[{ok},]"),
            format!("[{ok}] x"),
            format!("[{ok}"),
            format!("[{}", &ok[..10]),
            format!("{ok}"),
            "".to_string(),
            format!("[{{\"token\": \"{}\", \"xy\": [1, 2]}}]", T1.to_uppercase()),
            format!("[{{\"token\": \"{T1}\", \"token\": \"{T1}\", \"xy\": [1, 2]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1, 2, 3]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1e999, 2]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [01, 2]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1., 2]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [NaN, 2]}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1, 2], \"z\": \"a\\n\"}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1, 2], \"z\": \"é\"}}]"),
            format!("[{{\"token\": \"{T1}\", \"xy\": [1, 2], \"z\": tru}}]"),
            format!("[{{\"tok\\u0065n\": \"{T1}\", \"xy\": [1, 2]}}]"),
            format!("[{{\"token\": \"{T1}\"}}]"),
            format!("[[\"{T1}\", [1, 2]]]"),
        ];
        for c in &cases {
            assert!(rows(c.as_bytes()).is_err(), "accepted {c:?}");
        }
        assert!(rows(b"\xFF\xFE[]").is_err());
    }

    /// Rows read part by part, in order.
    fn rows_in_parts(
        text: &[u8],
        n: usize,
    ) -> Result<(usize, Vec<(u128, [f64; 2])>), &'static str> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        std::fs::write(&p, text).unwrap();
        let parts = split(&p, n)?;
        let mut out = Vec::new();
        for part in &parts {
            for_each_row_in::<Pair>(&p, *part, |r| {
                out.push((r.token, r.xy));
                Ok(())
            })?;
        }
        Ok((parts.len(), out))
    }

    fn big_table(rows: usize, sep: &str) -> String {
        let mut text = String::from("[\n");
        for i in 0..rows {
            if i > 0 {
                text.push_str(sep);
            }
            text.push_str(&format!(
                "{{\n\"token\": \"{:032x}\",\n\"pad\": \"{}\",\n\"xy\": [\n{i}.5,\n-{i}\n]\n}}",
                i + 1,
                "q".repeat(i % 300)
            ));
        }
        text.push_str("\n]\n");
        text
    }

    #[test]
    fn parts_read_every_row_once_in_order() {
        let text = big_table(60_000, ",\n");
        assert!(text.len() as u64 > MIN_SPLIT_BYTES);
        let (_, whole) = rows_in_parts(text.as_bytes(), 1).unwrap();
        assert_eq!(whole.len(), 60_000);
        for n in [2, 3, 7] {
            let (parts, got) = rows_in_parts(text.as_bytes(), n).unwrap();
            assert_eq!(parts, n);
            assert_eq!(got, whole, "{n} parts");
        }
        // Compact separators are found too.
        let compact = big_table(60_000, ",");
        assert_eq!(
            rows_in_parts(compact.as_bytes(), 4).unwrap().1.len(),
            60_000
        );
    }

    #[test]
    fn a_cut_inside_a_row_declines() {
        // Every row holds a nested `}, {` that looks like a row start.
        let mut text = String::from("[");
        for i in 0..40_000 {
            if i > 0 {
                text.push(',');
            }
            text.push_str(&format!(
                "{{\"token\": \"{:032x}\", \"n\": [{{\"a\": 1}}, {{\"b\": \"{}\"}}], \"xy\": [1, 2]}}",
                i + 1,
                "z".repeat(200)
            ));
        }
        text.push(']');
        assert!(text.len() as u64 > MIN_SPLIT_BYTES);
        let whole = rows(text.as_bytes()).unwrap();
        assert_eq!(whole.len(), 40_000);
        // Whether a cut lands between rows or inside one, nothing is read twice or skipped.
        match rows_in_parts(text.as_bytes(), 5) {
            Ok((_, got)) => assert_eq!(got, whole),
            Err(why) => assert!(why.contains("part"), "{why}"),
        }
        // A part that claims to end at a place that is not a row start.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        std::fs::write(&p, &text).unwrap();
        let inner = text.find("[{\"a\"").unwrap() as u64 + 1;
        let r = for_each_row_in::<Pair>(
            &p,
            Part {
                start: 0,
                end: Some(inner),
            },
            |_| Ok(()),
        );
        assert!(r.unwrap_err().contains("part"));
    }

    #[test]
    fn rows_across_chunk_boundaries_and_longer_than_a_chunk() {
        let pad = "p".repeat(CHUNK + 7);
        let mut text = String::from("[");
        for i in 0..3000 {
            if i > 0 {
                text.push(',');
            }
            let extra = if i == 1500 { pad.as_str() } else { "" };
            text.push_str(&format!(
                "{{\"token\": \"{:032x}\", \"pad\": \"{extra}\", \"xy\": [{i}.25, -{i}]}}\n",
                i + 1
            ));
        }
        text.push(']');
        let r = rows(text.as_bytes()).unwrap();
        assert_eq!(r.len(), 3000);
        for (i, (t, xy)) in r.iter().enumerate() {
            assert_eq!(*t, i as u128 + 1);
            assert_eq!(*xy, [i as f64 + 0.25, -(i as f64)]);
        }
    }

    #[test]
    fn numbers_parse_as_serde_json_parses_them() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut lits: Vec<String> = [
            "0",
            "-0",
            "-0.0",
            "1e-400",
            "-1e-400",
            "123456789012345678901234567890",
            "9007199254740993",
            "-9223372036854775808",
            "18446744073709551616",
            "1.7976931348623157e308",
            "2.2250738585072014e-308",
            "4.9e-324",
            "0.1",
            "1E+2",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        for _ in 0..20_000 {
            let v: f64 = f64::from_bits(rng.random::<u64>());
            if v.is_finite() && v.abs() < 1e290 {
                lits.push(format!("{v:?}"));
                lits.push(format!("{v:e}"));
            }
            let digits: u64 = rng.random();
            let scale = rng.random_range(0..25);
            lits.push(format!(
                "{}.{:0>w$}",
                digits / 10u64.pow(scale.min(19)),
                digits % 1000,
                w = 3
            ));
            lits.push(format!("-{}e-{scale}", digits));
            // Plain decimals of up to 20 digits, the point anywhere (the fast path's domain).
            let n = rng.random_range(1..=20usize);
            let all: String = (0..n)
                .map(|_| char::from(b'0' + rng.random_range(0..10u8)))
                .collect();
            let all = all.trim_start_matches('0');
            let all = if all.is_empty() { "0" } else { all };
            let point = rng.random_range(0..all.len());
            let sign = if rng.random::<bool>() { "-" } else { "" };
            lits.push(format!("{sign}0.{all}"));
            if point > 0 {
                lits.push(format!("{sign}{}.{}", &all[..point], &all[point..]));
            }
        }
        for lit in &lits {
            let text = format!("[{lit}]");
            let mut c = Cursor::new(text.as_bytes());
            c.i = 1;
            let Ok(s) = c.number() else {
                continue;
            };
            let ours: f64 = std::str::from_utf8(s).unwrap().parse().unwrap();
            let theirs: f64 = serde_json::from_str(lit).unwrap();
            assert_eq!(ours.to_bits(), theirs.to_bits(), "{lit}");
            let arr = parse_f64s::<1>(text.as_bytes());
            assert_eq!(arr[0].to_bits(), theirs.to_bits(), "{lit}");
        }
    }

    #[test]
    fn word_masks_flag_the_first_special_byte() {
        for a in 0..=255u8 {
            for pos in 0..8 {
                let mut bytes = [b'7'; 8];
                bytes[pos] = a;
                // Bytes after the first may be anything.
                for (k, b) in bytes.iter_mut().enumerate().skip(pos + 1) {
                    *b = (k as u8).wrapping_mul(97).wrapping_add(a);
                }
                let w = u64::from_le_bytes(bytes);
                let first = |m: u64| (m != 0).then(|| (m.trailing_zeros() / 8) as usize);
                let digit_end = bytes.iter().position(|b| !b.is_ascii_digit());
                assert_eq!(first(non_digits(w)), digit_end, "{bytes:?}");
                let special = bytes.iter().position(|&b| STRING_CLASS[b as usize] != 0);
                assert_eq!(first(string_special(w)), special, "{bytes:?}");
            }
        }
    }

    #[test]
    fn sixteen_byte_mask_flags_the_first_special_byte() {
        for a in 0..=255u8 {
            for pos in 0..16 {
                let mut bytes = [b'k'; 16];
                bytes[pos] = a;
                let m = special16(&bytes);
                let special = bytes.iter().position(|&b| STRING_CLASS[b as usize] != 0);
                let first = (m != 0).then(|| m.trailing_zeros() as usize);
                assert_eq!(first, special, "{bytes:?}");
            }
        }
    }

    #[test]
    fn hex_tokens_decode_as_the_digits_say() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for _ in 0..20_000 {
            let v: u128 = rng.random();
            let text = format!("{v:032x}");
            assert_eq!(
                hex_token(text.as_bytes()),
                (v != NO_TOKEN).then_some(v),
                "{text}"
            );
            // One byte changed to anything: decoded only when it is still a lower-case digit.
            let mut bad = text.clone().into_bytes();
            let k = rng.random_range(0..32);
            bad[k] = rng.random();
            let expect = std::str::from_utf8(&bad)
                .ok()
                .filter(|t| t.bytes().all(|c| matches!(c, b'0'..=b'9' | b'a'..=b'f')))
                .map(|t| u128::from_str_radix(t, 16).unwrap())
                .filter(|&v| v != NO_TOKEN);
            assert_eq!(hex_token(&bad), expect, "{bad:?}");
        }
        for c in 0..=255u8 {
            let mut t = [b'7'; 32];
            t[5] = c;
            assert_eq!(
                hex_token(&t).is_some(),
                matches!(c, b'0'..=b'9' | b'a'..=b'f'),
                "{c}"
            );
        }
    }

    #[test]
    fn integers_and_tokens() {
        let int = |s: &str| Cursor::new(format!("{s},").as_bytes()).int().ok();
        assert_eq!(int("1532400000000000"), Some(1532400000000000));
        assert_eq!(int("-12"), Some(-12));
        assert_eq!(int("9223372036854775807"), Some(i64::MAX));
        assert_eq!(int("9223372036854775808"), None);
        assert_eq!(int("-0"), None);
        assert_eq!(int("1.0"), None);
        assert_eq!(int("1e3"), None);
        assert_eq!(
            hex_token(T1.as_bytes()),
            Some(0x0123456789abcdef0123456789abcdef)
        );
        assert_eq!(hex_token(&[b'f'; 32]), None);
        assert_eq!(hex_token(b"0123"), None);
        assert_eq!(token_of(T1), hex_token(T1.as_bytes()));
    }
}
