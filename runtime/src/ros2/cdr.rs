//! CDR as ROS 2 puts it on the wire (XCDR1, little-endian): the 4-byte encapsulation header
//! `00 01 00 00`, then each primitive aligned to its size counted from the end of the header,
//! strings as a u32 length that includes the NUL, the bytes, the NUL; sequences as a u32 count and
//! the elements. The writer fills a fixed buffer (no allocation in the tick path); the reader
//! checks every length against what is left, so truncated or absurd input is an error.

/// Little-endian CDR encapsulation (CDR_LE).
pub const HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

pub struct Writer<'a> {
    buf: &'a mut [u8],
    pos: usize,
    overflow: bool,
}

impl<'a> Writer<'a> {
    /// A message into `buf`, starting with the encapsulation header.
    pub fn new(buf: &'a mut [u8]) -> Self {
        let mut w = Writer { buf, pos: 0, overflow: false };
        w.bytes(&HEADER);
        w
    }

    /// The serialised message, or None when it did not fit the buffer.
    pub fn finish(self) -> Option<&'a [u8]> {
        let Writer { buf, pos, overflow } = self;
        (!overflow).then_some(&buf[..pos])
    }

    fn bytes(&mut self, b: &[u8]) {
        match self.buf.get_mut(self.pos..self.pos + b.len()) {
            Some(dst) => {
                dst.copy_from_slice(b);
                self.pos += b.len();
            }
            None => self.overflow = true,
        }
    }

    fn align(&mut self, n: usize) {
        let pad = (n - (self.pos - HEADER.len()) % n) % n;
        self.bytes(&[0; 8][..pad]);
    }

    pub fn u8(&mut self, v: u8) {
        self.bytes(&[v]);
    }
    pub fn bool(&mut self, v: bool) {
        self.u8(v as u8);
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.bytes(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.bytes(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.bytes(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.bytes(&v.to_le_bytes());
    }
    /// A sequence's element count (the elements follow).
    pub fn len(&mut self, n: usize) {
        self.u32(n as u32);
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.bytes(s.as_bytes());
        self.u8(0);
    }

    /// A string formatted in place (no intermediate buffer): the length is patched afterwards.
    pub fn string_fmt(&mut self, args: core::fmt::Arguments) {
        self.u32(0);
        let len_at = self.pos - 4;
        let start = self.pos;
        let _ = core::fmt::Write::write_fmt(self, args);
        self.u8(0);
        if !self.overflow {
            let n = (self.pos - start) as u32;
            self.buf[len_at..len_at + 4].copy_from_slice(&n.to_le_bytes());
        }
    }
}

impl core::fmt::Write for Writer<'_> {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        self.bytes(s.as_bytes());
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReadError {
    #[error("not little-endian CDR (encapsulation {0:02x?})")]
    Encapsulation([u8; 4]),
    #[error("truncated: {need} more bytes at offset {at}")]
    Truncated { at: usize, need: usize },
    #[error("a string without its NUL or not UTF-8 at offset {0}")]
    BadString(usize),
}

pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Result<Self, ReadError> {
        match buf.get(..4) {
            Some(h) if h == HEADER => Ok(Reader { buf, pos: 4 }),
            Some(h) => Err(ReadError::Encapsulation([h[0], h[1], h[2], h[3]])),
            None => Err(ReadError::Truncated { at: 0, need: 4 - buf.len() }),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], ReadError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(e) => {
                let s = &self.buf[self.pos..e];
                self.pos = e;
                Ok(s)
            }
            None => Err(ReadError::Truncated { at: self.pos, need: n.saturating_sub(self.buf.len() - self.pos) }),
        }
    }

    fn align(&mut self, n: usize) -> Result<(), ReadError> {
        let pad = (n - (self.pos - HEADER.len()) % n) % n;
        self.take(pad).map(|_| ())
    }

    pub fn i32(&mut self) -> Result<i32, ReadError> {
        self.align(4)?;
        Ok(i32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    pub fn u32(&mut self) -> Result<u32, ReadError> {
        self.align(4)?;
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    pub fn f32(&mut self) -> Result<f32, ReadError> {
        self.align(4)?;
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    /// A string, checked against the bytes left before anything is read (an absurd length is an
    /// error, not an allocation).
    pub fn string(&mut self) -> Result<&'a str, ReadError> {
        let at = self.pos;
        let n = self.u32()? as usize;
        let b = self.take(n)?;
        match b.split_last() {
            Some((0, s)) => std::str::from_utf8(s).map_err(|_| ReadError::BadString(at)),
            _ => Err(ReadError::BadString(at)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_the_end_of_the_header() {
        let mut buf = [0xffu8; 64];
        let mut w = Writer::new(&mut buf);
        w.u8(7);
        w.f64(1.0); // 7 bytes of padding: offset 1 -> 8 after the header
        w.string("ab");
        w.f32(2.0);
        let out = w.finish().unwrap();
        let mut want = vec![0, 1, 0, 0, 7, 0, 0, 0, 0, 0, 0, 0];
        want.extend(1.0f64.to_le_bytes());
        want.extend([3, 0, 0, 0, b'a', b'b', 0, 0]); // length 3 with the NUL, then 1 pad byte
        want.extend(2.0f32.to_le_bytes());
        assert_eq!(out, &want[..]);
    }

    #[test]
    fn a_formatted_string_equals_the_plain_one_and_overflow_is_reported() {
        let (mut a, mut b) = ([0u8; 64], [0u8; 64]);
        let mut w = Writer::new(&mut a);
        w.u8(1);
        w.string_fmt(format_args!("{}-{:.1}", "x", 2.25f32));
        let fa = w.finish().unwrap().to_vec();
        let mut w = Writer::new(&mut b);
        w.u8(1);
        w.string("x-2.2");
        assert_eq!(fa, w.finish().unwrap());
        let mut small = [0u8; 8];
        let mut w = Writer::new(&mut small);
        w.string("too long for it");
        assert!(w.finish().is_none());
    }

    #[test]
    fn the_reader_refuses_truncated_and_absurd_input() {
        let mut buf = [0u8; 32];
        let mut w = Writer::new(&mut buf);
        w.string("hello");
        w.f32(1.5);
        let msg = w.finish().unwrap().to_vec();
        let mut r = Reader::new(&msg).unwrap();
        assert_eq!((r.string().unwrap(), r.f32().unwrap()), ("hello", 1.5));
        for cut in 0..msg.len() {
            let mut r = match Reader::new(&msg[..cut]) {
                Ok(r) => r,
                Err(_) => continue,
            };
            assert!(r.string().and_then(|_| r.f32()).is_err(), "cut at {cut} accepted");
        }
        let mut absurd = HEADER.to_vec();
        absurd.extend(u32::MAX.to_le_bytes());
        assert!(matches!(Reader::new(&absurd).unwrap().string(), Err(ReadError::Truncated { .. })));
        assert!(matches!(Reader::new(&[0, 0, 0, 0]), Err(ReadError::Encapsulation(_))));
    }
}
