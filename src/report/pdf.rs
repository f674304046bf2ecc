//! A small flowing-layout PDF writer on krilla: headings, wrapped paragraphs, bullet lists, tables and images on A4
//! pages with a running footer. Layout produces a display list first (so page counts are known for the footer and
//! tests can read the text), then krilla serialises it.
//!
//! Fonts are DejaVu Sans (regular, bold) from the `dejavu` crate, embedded and subsetted by krilla with ToUnicode
//! maps, so the text extracts. Output is deterministic: no time stamps except the creation date the caller passes,
//! and the document ID is derived from a caller-given string.

use std::sync::Arc;

use ab_glyph::{Font as _, FontRef};
use image::RgbImage;
use krilla::color::rgb;
use krilla::geom::{PathBuilder, Point, Rect, Size};
use krilla::image::Image;
use krilla::metadata::{DateTime, Metadata};
use krilla::num::NormalizedF32;
use krilla::page::PageSettings;
use krilla::paint::{Fill, Stroke};
use krilla::text::{Font, TextDirection};
use krilla::Document;

/// A4 in PDF points.
pub const PAGE_W: f32 = 595.276;
pub const PAGE_H: f32 = 841.89;
/// Margins, points.
pub const MARGIN: f32 = 42.0;
const FOOTER_H: f32 = 24.0;

/// A colour as 8-bit RGB.
pub type Rgb8 = [u8; 3];
pub const BLACK: Rgb8 = [0, 0, 0];
pub const GREY: Rgb8 = [90, 90, 90];
pub const RED: Rgb8 = [180, 20, 20];
pub const GREEN: Rgb8 = [20, 120, 40];
pub const ACCENT: Rgb8 = [20, 60, 130];

/// One drawing operation on a page (y down from the top-left corner, points).
#[derive(Debug, Clone)]
pub enum Op {
    Text {
        x: f32,
        y: f32,
        size: f32,
        bold: bool,
        colour: Rgb8,
        text: String,
    },
    Rect {
        x: f32,
        y: f32,
        w: f32,
        h: f32,
        fill: Rgb8,
    },
    Line {
        x1: f32,
        y1: f32,
        x2: f32,
        y2: f32,
        width: f32,
        colour: Rgb8,
    },
    /// An RGB image drawn into the box.
    Image {
        x: f32,
        y: f32,
        w: f32,
        h: f32,
        rgb: RawRgb,
    },
}

/// 8-bit RGB pixels handed to krilla as they are (no PNG round trip).
#[derive(Debug, Clone, Hash)]
pub struct RawRgb {
    pub data: Arc<Vec<u8>>,
    pub width: u32,
    pub height: u32,
}

impl krilla::image::CustomImage for RawRgb {
    fn color_channel(&self) -> &[u8] {
        &self.data
    }
    fn alpha_channel(&self) -> Option<&[u8]> {
        None
    }
    fn bits_per_component(&self) -> krilla::image::BitsPerComponent {
        krilla::image::BitsPerComponent::Eight
    }
    fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }
    fn icc_profile(&self) -> Option<&[u8]> {
        None
    }
    fn color_space(&self) -> krilla::image::ImageColorspace {
        krilla::image::ImageColorspace::Rgb
    }
}

/// The creation date written into the PDF's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PdfDate {
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub minute: u8,
    pub second: u8,
}

impl PdfDate {
    /// From a DICOM date `YYYYMMDD` (None if it does not parse).
    pub fn from_dicom(s: &str) -> Option<PdfDate> {
        let s = s.trim();
        if s.len() < 8 || !s.as_bytes()[..8].iter().all(|b| b.is_ascii_digit()) {
            return None;
        }
        let year: u16 = s[0..4].parse().ok()?;
        let month: u8 = s[4..6].parse().ok()?;
        let day: u8 = s[6..8].parse().ok()?;
        ((1..=12).contains(&month) && (1..=31).contains(&day)).then_some(PdfDate {
            year,
            month,
            day,
            hour: 0,
            minute: 0,
            second: 0,
        })
    }

    /// From seconds since 1970-01-01 UTC (as in `SOURCE_DATE_EPOCH`).
    pub fn from_unix(secs: i64) -> PdfDate {
        let days = secs.div_euclid(86_400);
        let rem = secs.rem_euclid(86_400);
        // Civil-from-days (H. Hinnant's algorithm).
        let z = days + 719_468;
        let era = z.div_euclid(146_097);
        let doe = z - era * 146_097;
        let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
        let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
        let mp = (5 * doy + 2) / 153;
        let day = (doy - (153 * mp + 2) / 5 + 1) as u8;
        let month = if mp < 10 { mp + 3 } else { mp - 9 } as u8;
        let year = (yoe + era * 400 + if month <= 2 { 1 } else { 0 }) as u16;
        PdfDate {
            year,
            month,
            day,
            hour: (rem / 3600) as u8,
            minute: (rem % 3600 / 60) as u8,
            second: (rem % 60) as u8,
        }
    }

    /// From `YYYY-MM-DD` or a DICOM `YYYYMMDD`.
    pub fn parse(s: &str) -> Option<PdfDate> {
        let digits: String = s.chars().filter(|c| c.is_ascii_digit()).collect();
        if digits.len() == 8 && s.trim().len() <= 10 {
            PdfDate::from_dicom(&digits)
        } else {
            None
        }
    }

    /// `YYYY-MM-DD`.
    pub fn iso_day(&self) -> String {
        format!("{:04}-{:02}-{:02}", self.year, self.month, self.day)
    }
}

/// Text measurement with the same fonts the PDF embeds.
#[derive(Debug)]
struct Measure {
    regular: FontRef<'static>,
    bold: FontRef<'static>,
}

impl Measure {
    fn new() -> Measure {
        Measure {
            regular: FontRef::try_from_slice(dejavu::sans::regular()).expect("the embedded DejaVu Sans parses"),
            bold: FontRef::try_from_slice(dejavu::sans::bold()).expect("the embedded DejaVu Sans Bold parses"),
        }
    }

    /// Width of `text` at `size` points.
    fn width(&self, text: &str, size: f32, bold: bool) -> f32 {
        let f = if bold { &self.bold } else { &self.regular };
        let upem = f.units_per_em().unwrap_or(2048.0);
        let units: f32 = text.chars().map(|c| f.h_advance_unscaled(f.glyph_id(c))).sum();
        units * size / upem
    }
}

/// A flowing layout over A4 pages.
#[derive(Debug)]
pub struct Layout {
    pages: Vec<Vec<Op>>,
    /// Cursor: distance from the top of the current page, points.
    y: f32,
    measure: Measure,
    footer_left: String,
}

/// Width of the text column.
pub const COLUMN_W: f32 = PAGE_W - 2.0 * MARGIN;

impl Layout {
    /// An empty document with one page; `footer_left` is printed at the foot of every page.
    pub fn new(footer_left: &str) -> Layout {
        Layout { pages: vec![Vec::new()], y: MARGIN, measure: Measure::new(), footer_left: footer_left.to_string() }
    }

    fn ops(&mut self) -> &mut Vec<Op> {
        self.pages.last_mut().expect("there is always a page")
    }

    fn bottom() -> f32 {
        PAGE_H - MARGIN - FOOTER_H
    }

    /// Start a new page.
    pub fn page_break(&mut self) {
        if self.ops().is_empty() {
            return;
        }
        self.pages.push(Vec::new());
        self.y = MARGIN;
    }

    /// Break the page unless `h` points fit below the cursor.
    pub fn ensure(&mut self, h: f32) {
        if self.y + h > Self::bottom() {
            self.page_break();
        }
    }

    /// Vertical space.
    pub fn space(&mut self, h: f32) {
        self.y += h;
    }

    /// Remaining height on the current page.
    pub fn remaining(&self) -> f32 {
        Self::bottom() - self.y
    }

    /// Text width in points.
    pub fn text_width(&self, text: &str, size: f32, bold: bool) -> f32 {
        self.measure.width(text, size, bold)
    }

    /// Split `text` into lines no wider than `width` (words longer than a line are split by characters).
    pub fn wrap(&self, text: &str, size: f32, bold: bool, width: f32) -> Vec<String> {
        let mut lines = Vec::new();
        for para in text.split('\n') {
            let mut line = String::new();
            for word in para.split_whitespace() {
                let candidate = if line.is_empty() { word.to_string() } else { format!("{line} {word}") };
                if self.measure.width(&candidate, size, bold) <= width {
                    line = candidate;
                    continue;
                }
                if !line.is_empty() {
                    lines.push(std::mem::take(&mut line));
                }
                if self.measure.width(word, size, bold) <= width {
                    line = word.to_string();
                } else {
                    for c in word.chars() {
                        line.push(c);
                        if self.measure.width(&line, size, bold) > width {
                            let last = line.pop().expect("just pushed");
                            lines.push(std::mem::take(&mut line));
                            line.push(last);
                        }
                    }
                }
            }
            lines.push(line);
        }
        lines
    }

    /// One line of text at an absolute position on the current page (y is the baseline).
    pub fn text_at(&mut self, x: f32, y: f32, size: f32, bold: bool, colour: Rgb8, text: &str) {
        if !text.is_empty() {
            self.ops().push(Op::Text { x, y, size, bold, colour, text: text.to_string() });
        }
    }

    /// A filled rectangle at an absolute position.
    pub fn rect(&mut self, x: f32, y: f32, w: f32, h: f32, fill: Rgb8) {
        self.ops().push(Op::Rect { x, y, w, h, fill });
    }

    /// A line at an absolute position.
    pub fn line(&mut self, x1: f32, y1: f32, x2: f32, y2: f32, width: f32, colour: Rgb8) {
        self.ops().push(Op::Line { x1, y1, x2, y2, width, colour });
    }

    /// A wrapped paragraph in the column, indented by `indent`.
    pub fn paragraph_styled(&mut self, text: &str, size: f32, bold: bool, colour: Rgb8, indent: f32) {
        let lead = size * 1.3;
        for l in self.wrap(text, size, bold, COLUMN_W - indent) {
            self.ensure(lead);
            self.y += lead;
            let y = self.y - size * 0.28;
            self.text_at(MARGIN + indent, y, size, bold, colour, &l);
        }
        self.y += size * 0.35;
    }

    /// A plain paragraph.
    pub fn paragraph(&mut self, text: &str) {
        self.paragraph_styled(text, 9.5, false, BLACK, 0.0);
    }

    /// A section heading with a rule under it (kept with at least `keep` points of what follows).
    pub fn heading(&mut self, text: &str, keep: f32) {
        self.ensure(30.0 + keep);
        self.y += 8.0;
        self.paragraph_styled(text, 13.0, true, ACCENT, 0.0);
        let y = self.y - 2.0;
        self.line(MARGIN, y, PAGE_W - MARGIN, y, 0.6, ACCENT);
        self.y += 4.0;
    }

    /// A sub-heading.
    pub fn subheading(&mut self, text: &str) {
        self.ensure(40.0);
        self.y += 3.0;
        self.paragraph_styled(text, 10.5, true, BLACK, 0.0);
    }

    /// A boxed warning across the column (a red bar on the left, a pale red tint): a bold title, then each item
    /// as its own wrapped paragraph. Page 1 puts every finding that must be read before the ports in such boxes.
    pub fn warning_box(&mut self, title: &str, items: &[String]) {
        let (size, lead, pad) = (9.5f32, 9.5f32 * 1.3, 6.0f32);
        let w = COLUMN_W - 2.0 * pad - 6.0;
        let title_lines = self.wrap(title, 11.0, true, w);
        let item_lines: Vec<Vec<String>> = items.iter().map(|t| self.wrap(t, size, false, w)).collect();
        let n_item: usize = item_lines.iter().map(|v| v.len()).sum();
        let h = 2.0 * pad + title_lines.len() as f32 * 11.0 * 1.3 + n_item as f32 * lead + 2.0 * items.len() as f32;
        self.ensure(h + 6.0);
        let top = self.y + 3.0;
        self.rect(MARGIN, top, COLUMN_W, h, [252, 232, 232]);
        self.rect(MARGIN, top, 4.0, h, RED);
        let x = MARGIN + 6.0 + pad;
        let mut y = top + pad;
        for t in &title_lines {
            y += 11.0 * 1.3;
            self.text_at(x, y - 11.0 * 0.28, 11.0, true, RED, t);
        }
        for lines in &item_lines {
            for t in lines {
                y += lead;
                self.text_at(x, y - size * 0.28, size, false, BLACK, t);
            }
            y += 2.0;
        }
        self.y = top + h + 6.0;
    }

    /// A bulleted list; each item wraps under its own indent.
    pub fn bullets(&mut self, items: &[String], colour: Rgb8) {
        let size = 9.5;
        let lead = size * 1.3;
        for item in items {
            let lines = self.wrap(item, size, false, COLUMN_W - 14.0);
            for (n, l) in lines.iter().enumerate() {
                self.ensure(lead);
                self.y += lead;
                let y = self.y - size * 0.28;
                if n == 0 {
                    self.text_at(MARGIN + 3.0, y, size, false, colour, "\u{2022}");
                }
                self.text_at(MARGIN + 14.0, y, size, false, colour, l);
            }
            self.y += 1.5;
        }
        self.y += 3.0;
    }

    /// A table: `widths` are fractions of the column; the header row is bold on a tint; cells wrap.
    pub fn table(&mut self, header: &[&str], rows: &[Vec<String>], widths: &[f32], size: f32) {
        let lead = size * 1.25;
        let total: f32 = widths.iter().sum();
        let ws: Vec<f32> = widths.iter().map(|w| w / total * COLUMN_W).collect();
        let draw_row = |this: &mut Layout, cells: &[String], bold: bool, tint: Option<Rgb8>| {
            let wrapped: Vec<Vec<String>> =
                cells.iter().zip(&ws).map(|(c, w)| this.wrap(c, size, bold, w - 6.0)).collect();
            let n = wrapped.iter().map(|w| w.len()).max().unwrap_or(1).max(1);
            let h = n as f32 * lead + 4.0;
            this.ensure(h);
            if let Some(t) = tint {
                this.rect(MARGIN, this.y, COLUMN_W, h, t);
            }
            let mut x = MARGIN;
            for (lines, w) in wrapped.iter().zip(&ws) {
                for (k, l) in lines.iter().enumerate() {
                    let y = this.y + 2.0 + (k as f32 + 1.0) * lead - size * 0.28;
                    this.text_at(x + 3.0, y, size, bold, BLACK, l);
                }
                x += w;
            }
            this.y += h;
            let y = this.y;
            this.line(MARGIN, y, PAGE_W - MARGIN, y, 0.3, [170, 170, 170]);
        };
        let hdr: Vec<String> = header.iter().map(|s| s.to_string()).collect();
        let has_header = hdr.iter().any(|h| !h.is_empty());
        self.ensure(3.0 * lead + 8.0);
        if has_header {
            draw_row(self, &hdr, true, Some([225, 232, 242]));
        } else {
            let y = self.y;
            self.line(MARGIN, y, PAGE_W - MARGIN, y, 0.3, [170, 170, 170]);
        }
        for (i, r) in rows.iter().enumerate() {
            if self.y + lead + 4.0 > Self::bottom() {
                self.page_break();
                if has_header {
                    draw_row(self, &hdr, true, Some([225, 232, 242]));
                }
            }
            draw_row(self, r, false, (i % 2 == 1).then_some([246, 246, 246]));
        }
        self.y += 6.0;
    }

    /// An image scaled to the column width (or to `max_h` points tall), centred, with a wrapped caption under it.
    pub fn figure(&mut self, img: &RgbImage, max_h: f32, caption: &str) {
        let (w, h) = (img.width().max(1) as f32, img.height().max(1) as f32);
        let mut dw = COLUMN_W;
        let mut dh = dw * h / w;
        if dh > max_h {
            dh = max_h;
            dw = dh * w / h;
        }
        let cap_lines = self.wrap(caption, 8.5, false, COLUMN_W).len() as f32;
        self.ensure(dh + cap_lines * 11.0 + 8.0);
        let x = MARGIN + (COLUMN_W - dw) / 2.0;
        let rgb = RawRgb { data: Arc::new(img.as_raw().clone()), width: img.width(), height: img.height() };
        let y = self.y;
        self.ops().push(Op::Image { x, y, w: dw, h: dh, rgb });
        self.y += dh + 3.0;
        self.paragraph_styled(caption, 8.5, false, GREY, 0.0);
        self.y += 4.0;
    }

    /// Every text string on every page, in order (for tests and the summary).
    pub fn text(&self) -> Vec<Vec<String>> {
        self.pages
            .iter()
            .map(|p| {
                p.iter()
                    .filter_map(|o| match o {
                        Op::Text { text, .. } => Some(text.clone()),
                        _ => None,
                    })
                    .collect()
            })
            .collect()
    }

    /// Number of pages so far.
    pub fn page_count(&self) -> usize {
        self.pages.len()
    }

    /// Serialise: footers ("page n of N"), metadata (title, creation date, a document ID from `id_seed`).
    pub fn finish(mut self, title: &str, date: PdfDate, id_seed: &str) -> Result<Vec<u8>, String> {
        let n = self.pages.len();
        // Shorten the left footer so that it never runs into the page number.
        let mut footer_left = self.footer_left.clone();
        let room = COLUMN_W - self.measure.width("page 999 of 999", 7.5, false) - 12.0;
        if self.measure.width(&footer_left, 7.5, false) > room {
            let mut chars: Vec<char> = footer_left.chars().collect();
            while !chars.is_empty()
                && self.measure.width(&format!("{}\u{2026}", String::from_iter(&chars)), 7.5, false) > room
            {
                chars.pop();
            }
            footer_left = format!("{}\u{2026}", String::from_iter(&chars));
        }
        for (i, page) in self.pages.iter_mut().enumerate() {
            let y = PAGE_H - MARGIN + 4.0;
            page.push(Op::Line {
                x1: MARGIN,
                y1: y - 12.0,
                x2: PAGE_W - MARGIN,
                y2: y - 12.0,
                width: 0.4,
                colour: GREY,
            });
            page.push(Op::Text { x: MARGIN, y, size: 7.5, bold: false, colour: GREY, text: footer_left.clone() });
            let right = format!("page {} of {n}", i + 1);
            let w = self.measure.width(&right, 7.5, false);
            page.push(Op::Text { x: PAGE_W - MARGIN - w, y, size: 7.5, bold: false, colour: GREY, text: right });
        }
        let regular = Font::new(dejavu::sans::regular().into(), 0).ok_or("DejaVu Sans does not load")?;
        let bold = Font::new(dejavu::sans::bold().into(), 0).ok_or("DejaVu Sans Bold does not load")?;
        let mut doc = Document::new();
        for ops in &self.pages {
            let settings = PageSettings::from_wh(PAGE_W, PAGE_H).ok_or("bad page size")?;
            let mut page = doc.start_page_with(settings);
            let mut s = page.surface();
            for op in ops {
                match op {
                    Op::Text { x, y, size, bold: b, colour, text } => {
                        s.set_fill(Some(fill(*colour)));
                        let font = if *b { bold.clone() } else { regular.clone() };
                        s.draw_text(Point::from_xy(*x, *y), font, *size, text, false, TextDirection::Auto);
                    }
                    Op::Rect { x, y, w, h, fill: c } => {
                        let mut pb = PathBuilder::new();
                        if let Some(r) = Rect::from_xywh(*x, *y, *w, *h) {
                            pb.push_rect(r);
                        }
                        if let Some(path) = pb.finish() {
                            s.set_stroke(None);
                            s.set_fill(Some(fill(*c)));
                            s.draw_path(&path);
                        }
                    }
                    Op::Line { x1, y1, x2, y2, width, colour } => {
                        let mut pb = PathBuilder::new();
                        pb.move_to(*x1, *y1);
                        pb.line_to(*x2, *y2);
                        if let Some(path) = pb.finish() {
                            s.set_fill(None);
                            s.set_stroke(Some(Stroke {
                                paint: rgb::Color::new(colour[0], colour[1], colour[2]).into(),
                                width: *width,
                                ..Default::default()
                            }));
                            s.draw_path(&path);
                            s.set_stroke(None);
                        }
                    }
                    Op::Image { x, y, w, h, rgb } => {
                        let img = Image::from_custom(rgb.clone(), true)?;
                        let size = Size::from_wh(*w, *h).ok_or("bad image size")?;
                        s.push_transform(&krilla::geom::Transform::from_translate(*x, *y));
                        s.draw_image(img, size);
                        s.pop();
                    }
                }
            }
            s.finish();
            page.finish();
        }
        let dt = DateTime::new(date.year)
            .month(date.month)
            .day(date.day)
            .hour(date.hour)
            .minute(date.minute)
            .second(date.second)
            .utc_offset_hour(0)
            .utc_offset_minute(0);
        doc.set_metadata(
            Metadata::new()
                .title(title.to_string())
                .creator(format!("portplan {}", crate::provenance::TOOL_VERSION))
                .producer("portplan (krilla)".to_string())
                .creation_date(dt)
                .document_id(id_seed.to_string()),
        );
        doc.finish().map_err(|e| format!("{e:?}"))
    }
}

fn fill(c: Rgb8) -> Fill {
    Fill { paint: rgb::Color::new(c[0], c[1], c[2]).into(), opacity: NormalizedF32::ONE, rule: Default::default() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates() {
        assert_eq!(PdfDate::from_dicom("20200315").unwrap().iso_day(), "2020-03-15");
        assert!(PdfDate::from_dicom("2020").is_none());
        assert!(PdfDate::from_dicom("20201315").is_none());
        let d = PdfDate::from_unix(1_700_000_000);
        assert_eq!((d.year, d.month, d.day, d.hour, d.minute, d.second), (2023, 11, 14, 22, 13, 20));
        assert_eq!(PdfDate::from_unix(0).iso_day(), "1970-01-01");
        assert_eq!(PdfDate::parse("2024-02-29").unwrap().iso_day(), "2024-02-29");
    }

    #[test]
    fn wrapping_respects_the_width_and_pdf_is_deterministic() {
        let mut l = Layout::new("footer");
        let text = "right 3rd ICS, 1.5 cm medial to the anterior axillary line; ".repeat(10);
        for line in l.wrap(&text, 10.0, false, 200.0) {
            assert!(l.text_width(&line, 10.0, false) <= 200.0 + 1e-3, "{line}");
        }
        l.heading("Heading", 0.0);
        l.paragraph(&text);
        l.table(&["a", "b"], &[vec!["1".into(), "2".into()]], &[1.0, 2.0], 9.0);
        let date = PdfDate::from_dicom("20200101").unwrap();
        let a = Layout::new("f");
        let pdf_a = a.finish("t", date, "id").unwrap();
        let pdf_b = Layout::new("f").finish("t", date, "id").unwrap();
        assert_eq!(pdf_a, pdf_b);
        let pdf = l.finish("t", date, "id").unwrap();
        assert!(pdf.starts_with(b"%PDF-"));
    }
}
