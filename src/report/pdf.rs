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

/// What kind of block an item on a page is (see [`Layout::pages_used`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ItemKind {
    /// A section heading or sub-heading.
    Heading,
    /// Paragraphs and bullet lists.
    Text,
    Table,
    /// A red warning box.
    Warning,
    /// An image with its caption.
    Figure,
}

/// One block's part on one page: its kind, a label (a figure's name, a heading's text, else empty) and its
/// vertical extent (points from the top of the page, measured from what was drawn).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PageItem {
    pub kind: ItemKind,
    pub label: String,
    pub top_pt: f32,
    pub height_pt: f32,
}

/// How one page is used: its items in order, and the fraction of the printable height (from the top margin to
/// the footer) down to the lowest thing drawn.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PageUse {
    pub used: f32,
    pub items: Vec<PageItem>,
}

impl PageUse {
    /// The names of the figures on the page.
    pub fn figures(&self) -> Vec<&str> {
        self.items.iter().filter(|i| i.kind == ItemKind::Figure).map(|i| i.label.as_str()).collect()
    }
}

/// The pages (1-based) that hold a figure above a blank half page: every page but the last that holds a figure and
/// is used to less than half its printable height. The page packing of [`Layout::figure`] leaves none.
pub fn figure_over_blank_half(pages: &[PageUse]) -> Vec<usize> {
    let last = pages.len().saturating_sub(1);
    (0..last).filter(|&i| !pages[i].figures().is_empty() && pages[i].used < 0.5).map(|i| i + 1).collect()
}

/// The smallest scale a figure is drawn at to share a page (see [`Layout::figure`]).
pub const MIN_FIGURE_SCALE: f32 = 0.7;

/// A heading or figure waiting to be packed (see [`Layout::figure`]).
#[derive(Debug)]
enum Pending {
    Heading { text: String, keep: f32 },
    Figure { name: String, img: RgbImage, max_h: f32, caption: String },
}

/// A flowing layout over A4 pages.
#[derive(Debug)]
pub struct Layout {
    pages: Vec<Vec<Op>>,
    /// For each op of each page, the block (index into `blocks`) it belongs to.
    tags: Vec<Vec<usize>>,
    /// Every block begun so far: its kind and label.
    blocks: Vec<(ItemKind, String)>,
    /// Headings and figures not yet placed: packed together when anything else comes (see [`Layout::figure`]).
    pending: Vec<Pending>,
    /// Cursor: distance from the top of the current page, points.
    y: f32,
    measure: Measure,
    footer_left: String,
}

/// Width of the text column.
pub const COLUMN_W: f32 = PAGE_W - 2.0 * MARGIN;

/// Printable height of a page: from the top margin to the footer.
pub const PRINTABLE_H: f32 = PAGE_H - 2.0 * MARGIN - FOOTER_H;

/// Height of a caption: 3 pt above, its lines at 8.5 pt, 4 pt below (as [`Layout::figure`] draws it).
const CAPTION_SIZE: f32 = 8.5;

/// A page that a run of figures leaves with less than this fraction of its printable height used counts as half
/// blank (a little above one half, so that what is drawn, a few points less than what is reserved, is above it).
const HALF_BLANK: f32 = 0.55;

/// The cost of one way to pack a run of figures, compared lexicographically: fewer pages left half blank, then
/// fewer page breaks, then fewer headings below the top of a page, then the largest smallest scale.
#[derive(Debug, Clone, Copy)]
struct PackCost {
    half_blank: usize,
    breaks: usize,
    mid_headings: usize,
    min_scale: f32,
}

impl PackCost {
    const NONE: PackCost = PackCost { half_blank: 0, breaks: 0, mid_headings: 0, min_scale: 1.0 };

    fn better_than(&self, o: &PackCost) -> bool {
        let (a, b) = ((self.half_blank, self.breaks, self.mid_headings), (o.half_blank, o.breaks, o.mid_headings));
        a < b || (a == b && self.min_scale > o.min_scale + 1e-4)
    }
    fn after_break(self) -> PackCost {
        PackCost { breaks: self.breaks + 1, ..self }
    }
    fn then(self, o: PackCost) -> PackCost {
        PackCost {
            half_blank: self.half_blank + o.half_blank,
            breaks: self.breaks + o.breaks,
            mid_headings: self.mid_headings + o.mid_headings,
            min_scale: self.min_scale.min(o.min_scale),
        }
    }
}

/// A figure with the headings that lead into it, measured for packing.
#[derive(Debug)]
struct Unit {
    headings: Vec<String>,
    /// Height of the headings and the caption (they do not scale).
    fixed: f32,
    /// Drawn size at scale 1: the column width, or less when `max_h` caps the height.
    natural: (f32, f32),
    /// Height at the full column width.
    full_h: f32,
}

impl Layout {
    /// An empty document with one page; `footer_left` is printed at the foot of every page.
    pub fn new(footer_left: &str) -> Layout {
        Layout {
            pages: vec![Vec::new()],
            tags: vec![Vec::new()],
            blocks: Vec::new(),
            pending: Vec::new(),
            y: MARGIN,
            measure: Measure::new(),
            footer_left: footer_left.to_string(),
        }
    }

    fn push(&mut self, op: Op) {
        let tag = self.blocks.len().saturating_sub(1);
        self.pages.last_mut().expect("there is always a page").push(op);
        self.tags.last_mut().expect("there is always a page").push(tag);
    }

    fn page_is_empty(&self) -> bool {
        self.pages.last().is_none_or(|p| p.is_empty())
    }

    fn bottom() -> f32 {
        PAGE_H - MARGIN - FOOTER_H
    }

    /// Start a block of `kind`: what was pending is placed first.
    fn begin(&mut self, kind: ItemKind, label: &str) {
        self.flush();
        self.blocks.push((kind, label.to_string()));
    }

    fn new_page(&mut self) {
        if self.page_is_empty() {
            return;
        }
        self.pages.push(Vec::new());
        self.tags.push(Vec::new());
        self.y = MARGIN;
    }

    /// Start a new page.
    pub fn page_break(&mut self) {
        self.flush();
        self.new_page();
    }

    /// Break the page unless `h` points fit below the cursor.
    pub fn ensure(&mut self, h: f32) {
        self.flush();
        if self.y + h > Self::bottom() {
            self.new_page();
        }
    }

    /// Vertical space.
    pub fn space(&mut self, h: f32) {
        self.flush();
        self.y += h;
    }

    /// Remaining height on the current page.
    pub fn remaining(&mut self) -> f32 {
        self.flush();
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
            self.push(Op::Text { x, y, size, bold, colour, text: text.to_string() });
        }
    }

    /// A filled rectangle at an absolute position.
    pub fn rect(&mut self, x: f32, y: f32, w: f32, h: f32, fill: Rgb8) {
        self.push(Op::Rect { x, y, w, h, fill });
    }

    /// A line at an absolute position.
    pub fn line(&mut self, x1: f32, y1: f32, x2: f32, y2: f32, width: f32, colour: Rgb8) {
        self.push(Op::Line { x1, y1, x2, y2, width, colour });
    }

    /// Height [`Layout::draw_paragraph`] takes for `lines` lines at `size`.
    fn paragraph_height(lines: usize, size: f32) -> f32 {
        lines as f32 * size * 1.3 + size * 0.35
    }

    /// Draw a wrapped paragraph at the cursor; with `may_break` a line that does not fit starts a new page.
    #[allow(clippy::too_many_arguments)]
    fn draw_paragraph(&mut self, text: &str, size: f32, bold: bool, colour: Rgb8, indent: f32, may_break: bool) {
        let lead = size * 1.3;
        for l in self.wrap(text, size, bold, COLUMN_W - indent) {
            if may_break && self.y + lead > Self::bottom() {
                self.new_page();
            }
            self.y += lead;
            let y = self.y - size * 0.28;
            self.text_at(MARGIN + indent, y, size, bold, colour, &l);
        }
        self.y += size * 0.35;
    }

    /// A wrapped paragraph in the column, indented by `indent`.
    pub fn paragraph_styled(&mut self, text: &str, size: f32, bold: bool, colour: Rgb8, indent: f32) {
        self.begin(ItemKind::Text, "");
        self.draw_paragraph(text, size, bold, colour, indent, true);
    }

    /// A plain paragraph.
    pub fn paragraph(&mut self, text: &str) {
        self.paragraph_styled(text, 9.5, false, BLACK, 0.0);
    }

    /// Height of a heading of `text` as [`Layout::draw_heading`] draws it.
    fn heading_height(&self, text: &str) -> f32 {
        8.0 + Self::paragraph_height(self.wrap(text, 13.0, true, COLUMN_W).len(), 13.0) + 4.0
    }

    fn draw_heading(&mut self, text: &str) {
        self.blocks.push((ItemKind::Heading, text.to_string()));
        self.y += 8.0;
        self.draw_paragraph(text, 13.0, true, ACCENT, 0.0, false);
        let y = self.y - 2.0;
        self.line(MARGIN, y, PAGE_W - MARGIN, y, 0.6, ACCENT);
        self.y += 4.0;
    }

    /// A section heading with a rule under it, kept with at least `keep` points of what follows; a heading
    /// followed by a figure is kept with the figure (`keep` is then not used, see [`Layout::figure`]).
    pub fn heading(&mut self, text: &str, keep: f32) {
        self.pending.push(Pending::Heading { text: text.to_string(), keep });
    }

    /// A sub-heading.
    pub fn subheading(&mut self, text: &str) {
        self.ensure(40.0);
        self.begin(ItemKind::Heading, text);
        self.y += 3.0;
        self.draw_paragraph(text, 10.5, true, BLACK, 0.0, true);
    }

    /// A boxed warning across the column (a red bar on the left, a pale red tint): a bold title, then each item
    /// as its own wrapped paragraph. Page 1 puts every finding that must be read before the ports in such boxes.
    pub fn warning_box(&mut self, title: &str, items: &[String]) {
        self.begin(ItemKind::Warning, title);
        let (size, lead, pad) = (9.5f32, 9.5f32 * 1.3, 6.0f32);
        let w = COLUMN_W - 2.0 * pad - 6.0;
        let title_lines = self.wrap(title, 11.0, true, w);
        let item_lines: Vec<Vec<String>> = items.iter().map(|t| self.wrap(t, size, false, w)).collect();
        let n_item: usize = item_lines.iter().map(|v| v.len()).sum();
        let h = 2.0 * pad + title_lines.len() as f32 * 11.0 * 1.3 + n_item as f32 * lead + 2.0 * items.len() as f32;
        if self.y + h + 6.0 > Self::bottom() {
            self.new_page();
        }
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
        self.begin(ItemKind::Text, "");
        let size = 9.5;
        let lead = size * 1.3;
        for item in items {
            let lines = self.wrap(item, size, false, COLUMN_W - 14.0);
            for (n, l) in lines.iter().enumerate() {
                if self.y + lead > Self::bottom() {
                    self.new_page();
                }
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
        self.begin(ItemKind::Table, header.first().copied().unwrap_or(""));
        let lead = size * 1.25;
        let total: f32 = widths.iter().sum();
        let ws: Vec<f32> = widths.iter().map(|w| w / total * COLUMN_W).collect();
        let draw_row = |this: &mut Layout, cells: &[String], bold: bool, tint: Option<Rgb8>| {
            let wrapped: Vec<Vec<String>> =
                cells.iter().zip(&ws).map(|(c, w)| this.wrap(c, size, bold, w - 6.0)).collect();
            let n = wrapped.iter().map(|w| w.len()).max().unwrap_or(1).max(1);
            let h = n as f32 * lead + 4.0;
            if this.y + h > Self::bottom() {
                this.new_page();
            }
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
        if self.y + 3.0 * lead + 8.0 > Self::bottom() {
            self.new_page();
        }
        if has_header {
            draw_row(self, &hdr, true, Some([225, 232, 242]));
        } else {
            let y = self.y;
            self.line(MARGIN, y, PAGE_W - MARGIN, y, 0.3, [170, 170, 170]);
        }
        for (i, r) in rows.iter().enumerate() {
            if self.y + lead + 4.0 > Self::bottom() {
                self.new_page();
                if has_header {
                    draw_row(self, &hdr, true, Some([225, 232, 242]));
                }
            }
            draw_row(self, r, false, (i % 2 == 1).then_some([246, 246, 246]));
        }
        self.y += 6.0;
    }

    /// A figure named `name` (an image with a wrapped caption under it), centred in the column.
    ///
    /// **Page packing.** Figures are not placed at once: a figure, with the headings just before it, waits until
    /// something other than a figure or a heading comes (or the document ends); that run of figures is then packed
    /// onto pages together, so that no page holds a single figure above a blank half page:
    /// - a figure's size at scale 1 is the column width, its height capped at `max_h`;
    /// - figures that share a page are drawn at one common scale, from 1 down to [`MIN_FIGURE_SCALE`], whatever
    ///   fits (captions and headings keep their size); so two figures share a page, or a figure shrinks a little
    ///   to stay under the text or table before it;
    /// - a figure that stands alone on a page is scaled to the full column width (not capped by `max_h`), or to the
    ///   page's height when that is less;
    /// - a heading stays on the page of the figure after it;
    /// - of the ways to cut the run into pages, the one chosen leaves the fewest pages less than 55% used (not
    ///   counting the run's last page, which what follows fills), then has the fewest page breaks, then the fewest
    ///   headings below the top of a page (a section starts a page when that costs no page), then the largest
    ///   smallest scale.
    ///
    /// What follows a run flows on below its last figure, so a figure that ends up alone on its page shares it
    /// with the text or table after it; the report therefore has no forced page breaks between sections.
    pub fn figure(&mut self, name: &str, img: &RgbImage, max_h: f32, caption: &str) {
        self.pending.push(Pending::Figure {
            name: name.to_string(),
            img: img.clone(),
            max_h,
            caption: caption.to_string(),
        });
    }

    /// Place what is pending: the run of headings and figures, packed as [`Layout::figure`] describes; headings
    /// after the run's last figure are drawn as ordinary headings.
    fn flush(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        let pending = std::mem::take(&mut self.pending);
        let mut units: Vec<Unit> = Vec::new();
        let mut figs: Vec<(String, RgbImage, String)> = Vec::new();
        let mut headings: Vec<String> = Vec::new();
        let mut trailing: Vec<(String, f32)> = Vec::new();
        for p in pending {
            match p {
                Pending::Heading { text, keep } => {
                    headings.push(text.clone());
                    trailing.push((text, keep));
                }
                Pending::Figure { name, img, max_h, caption } => {
                    let (w, h) = (img.width().max(1) as f32, img.height().max(1) as f32);
                    let full_h = COLUMN_W * h / w;
                    let natural = if full_h > max_h { (max_h * w / h, max_h) } else { (COLUMN_W, full_h) };
                    let cap_lines = self.wrap(&caption, CAPTION_SIZE, false, COLUMN_W).len();
                    let hs = std::mem::take(&mut headings);
                    let fixed = hs.iter().map(|t| self.heading_height(t)).sum::<f32>()
                        + 3.0
                        + Self::paragraph_height(cap_lines, CAPTION_SIZE)
                        + 4.0;
                    units.push(Unit { headings: hs, fixed, natural, full_h });
                    figs.push((name, img, caption));
                    trailing.clear();
                }
            }
        }
        if !units.is_empty() {
            let fresh = self.page_is_empty();
            for (k, (group, scale, new_page)) in
                self.pack(&units, Self::bottom() - self.y, fresh).into_iter().enumerate()
            {
                if new_page && !(k == 0 && fresh) {
                    self.new_page();
                }
                let alone = group.len() == 1 && self.page_is_empty();
                for i in group {
                    for t in &units[i].headings {
                        self.draw_heading(t);
                    }
                    let (name, img, caption) = &figs[i];
                    let (dw, dh) = if alone {
                        (COLUMN_W * scale, units[i].full_h * scale)
                    } else {
                        (units[i].natural.0 * scale, units[i].natural.1 * scale)
                    };
                    self.blocks.push((ItemKind::Figure, name.clone()));
                    let rgb = RawRgb { data: Arc::new(img.as_raw().clone()), width: img.width(), height: img.height() };
                    let (x, y) = (MARGIN + (COLUMN_W - dw) / 2.0, self.y);
                    self.push(Op::Image { x, y, w: dw, h: dh, rgb });
                    self.y += dh + 3.0;
                    self.draw_paragraph(caption, CAPTION_SIZE, false, GREY, 0.0, false);
                    self.y += 4.0;
                }
            }
        }
        for (text, keep) in trailing {
            if self.y + 30.0 + keep > Self::bottom() {
                self.new_page();
            }
            self.draw_heading(&text);
        }
    }

    /// Cut `units` into pages (see [`Layout::figure`]): the groups in order, each with its scale and whether it
    /// starts a new page. `first` is the height left on the current page, `fresh` whether nothing is on it yet.
    fn pack(&self, units: &[Unit], first: f32, fresh: bool) -> Vec<(Vec<usize>, f32, bool)> {
        let n = units.len();
        // The scale at which units [i, j) fit into `avail`, `alone` on an otherwise empty page (None: not at or
        // above MIN_FIGURE_SCALE; a unit alone on an empty page always fits, shrunk as far as the page needs).
        let fit = |i: usize, j: usize, avail: f32, alone: bool| -> Option<f32> {
            let fixed: f32 = units[i..j].iter().map(|u| u.fixed).sum();
            if alone && j == i + 1 {
                return Some(((avail - fixed) / units[i].full_h).clamp(0.05, 1.0));
            }
            let s = ((avail - fixed) / units[i..j].iter().map(|u| u.natural.1).sum::<f32>()).min(1.0);
            (s >= MIN_FIGURE_SCALE).then_some(s)
        };
        // The scale a group shows its figures at, against their size at scale 1 (a unit alone grows past it).
        let shown = |i: usize, j: usize, s: f32, alone: bool| -> f32 {
            if alone && j == i + 1 {
                (s * units[i].full_h / units[i].natural.1).min(1.0)
            } else {
                s
            }
        };
        let mids = |i: usize, j: usize, at_top: bool| -> usize {
            units[i..j].iter().skip(usize::from(at_top)).filter(|u| !u.headings.is_empty()).count()
        };
        // The cost of group [i, j) at scale s on a page with `above` points already used. Its page is half blank
        // when the group leaves it so, unless the group ends the run: what follows the run flows on below it.
        let cost = |i: usize, j: usize, s: f32, above: f32, alone: bool| -> PackCost {
            let figures: f32 =
                if alone && j == i + 1 { units[i].full_h } else { units[i..j].iter().map(|u| u.natural.1).sum() };
            let used = above + units[i..j].iter().map(|u| u.fixed).sum::<f32>() + s * figures;
            PackCost {
                half_blank: usize::from(j < n && used < HALF_BLANK * PRINTABLE_H),
                breaks: 0,
                mid_headings: mids(i, j, above == 0.0),
                min_scale: shown(i, j, s, alone),
            }
        };
        // best[i]: the best packing of units i.. starting on an empty page, as (cost, end of its first group).
        let mut best: Vec<Option<(PackCost, usize, f32)>> = vec![None; n + 1];
        best[n] = Some((PackCost::NONE, n, 1.0));
        for i in (0..n).rev() {
            for j in i + 1..=n {
                let Some(s) = fit(i, j, PRINTABLE_H, true) else { continue };
                let here = cost(i, j, s, 0.0, true);
                let rest =
                    if j < n { best[j].expect("filled from the end").0.after_break() } else { best[n].expect("set").0 };
                let total = here.then(rest);
                if best[i].is_none_or(|(b, _, _)| total.better_than(&b)) {
                    best[i] = Some((total, j, s));
                }
            }
        }
        // The first group: on the current page when it is empty (as any other page), else j0 units below what is
        // there (j0 = 0: break first).
        let mut first_group: Option<(PackCost, usize, f32)> = None;
        if !fresh {
            first_group = Some((best[0].expect("a unit alone always fits").0.after_break(), 0, 1.0));
            for j in 1..=n {
                let Some(s) = fit(0, j, first, false) else { continue };
                let here = cost(0, j, s, PRINTABLE_H - first, false);
                let rest = if j < n { best[j].expect("filled").0.after_break() } else { best[n].expect("set").0 };
                let total = here.then(rest);
                if first_group.is_none_or(|(b, _, _)| total.better_than(&b)) {
                    first_group = Some((total, j, s));
                }
            }
        }
        let mut out = Vec::new();
        let mut i = 0;
        if let Some((_, j, s)) = first_group {
            if j > 0 {
                out.push(((0..j).collect(), s, false));
            }
            i = j;
        }
        while i < n {
            let (_, j, s) = best[i].expect("filled");
            out.push(((i..j).collect(), s, true));
            i = j;
        }
        out
    }

    /// Every text string on every page, in order (for tests and the summary).
    pub fn text(&mut self) -> Vec<Vec<String>> {
        self.flush();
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

    /// How each page is used: its blocks with their kinds and extents, and the fraction of the printable height
    /// down to the lowest thing drawn (text from its ascender to its descender, images and rules as drawn).
    pub fn pages_used(&mut self) -> Vec<PageUse> {
        self.flush();
        self.pages
            .iter()
            .zip(&self.tags)
            .map(|(ops, tags)| {
                let mut items: Vec<(usize, f32, f32)> = Vec::new();
                for (op, &tag) in ops.iter().zip(tags) {
                    let (top, bot) = match op {
                        Op::Text { y, size, .. } => (y - 0.93 * size, y + 0.24 * size),
                        Op::Rect { y, h, .. } | Op::Image { y, h, .. } => (*y, y + h),
                        Op::Line { y1, y2, .. } => (y1.min(*y2), y1.max(*y2)),
                    };
                    match items.last_mut() {
                        Some(last) if last.0 == tag => {
                            last.1 = last.1.min(top);
                            last.2 = last.2.max(bot);
                        }
                        _ => items.push((tag, top, bot)),
                    }
                }
                let lowest = items.iter().map(|it| it.2).fold(MARGIN, f32::max);
                PageUse {
                    used: ((lowest - MARGIN) / PRINTABLE_H).clamp(0.0, 1.0),
                    items: items
                        .into_iter()
                        .map(|(tag, top, bot)| {
                            let (kind, label) =
                                self.blocks.get(tag).cloned().unwrap_or((ItemKind::Text, String::new()));
                            PageItem { kind, label, top_pt: top, height_pt: bot - top }
                        })
                        .collect(),
                }
            })
            .collect()
    }

    /// Number of pages so far.
    pub fn page_count(&mut self) -> usize {
        self.flush();
        self.pages.len()
    }
    /// Serialise: footers ("page n of N"), metadata (title, creation date, a document ID from `id_seed`).
    pub fn finish(mut self, title: &str, date: PdfDate, id_seed: &str) -> Result<Vec<u8>, String> {
        self.flush();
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

    /// The images drawn on each page: (width, height) in points.
    fn images(l: &mut Layout) -> Vec<Vec<(f32, f32)>> {
        l.flush();
        l.pages
            .iter()
            .map(|p| {
                p.iter().filter_map(|o| if let Op::Image { w, h, .. } = o { Some((*w, *h)) } else { None }).collect()
            })
            .collect()
    }

    /// An image `h` px tall and 1400 px wide (at the column width: 511 pt by `h` x 0.365 pt).
    fn img(h: u32) -> RgbImage {
        RgbImage::from_pixel(1400, h, image::Rgb([200, 200, 200]))
    }

    #[test]
    fn two_figures_too_tall_for_a_page_share_it_at_one_scale() {
        let mut l = Layout::new("f");
        l.heading("Section", 330.0);
        l.figure("a", &img(1030), 560.0, "first");
        l.figure("b", &img(1030), 560.0, "second");
        l.paragraph("what follows");
        let pages = l.pages_used();
        assert_eq!(pages[0].figures(), ["a", "b"], "{pages:?}");
        let im = images(&mut l);
        let full = COLUMN_W * 1030.0 / 1400.0;
        let (a, b) = (im[0][0], im[0][1]);
        assert!((a.1 - b.1).abs() < 1e-3 && a.1 < full && a.1 >= MIN_FIGURE_SCALE * full - 1e-3, "{a:?} {b:?}");
        assert!(pages[0].used > 0.97, "the page is filled: {}", pages[0].used);
        assert_eq!(pages[0].items[0].kind, ItemKind::Heading);
    }

    #[test]
    fn a_figure_alone_on_its_page_fills_the_column_width_and_text_flows_under_it() {
        let mut l = Layout::new("f");
        l.paragraph("text above");
        l.space(500.0);
        l.figure("a", &img(1030), 300.0, "capped at 300 pt where it shares a page");
        l.paragraph("the next section's text");
        let im = images(&mut l);
        assert!(im[0].is_empty(), "no room on page 1 even at the smallest scale: {im:?}");
        assert!((im[1][0].0 - COLUMN_W).abs() < 1e-3, "alone, it takes the column width: {:?}", im[1][0]);
        let pages = l.pages_used();
        assert_eq!(pages.len(), 2);
        assert_eq!(pages[1].items.last().unwrap().kind, ItemKind::Text, "the text flows under it: {pages:?}");
    }

    #[test]
    fn a_figure_shrinks_to_stay_under_the_text_before_it() {
        let mut l = Layout::new("f");
        l.paragraph("text above");
        l.space(380.0);
        l.figure("a", &img(1030), 560.0, "caption");
        let im = images(&mut l);
        assert_eq!(im[0].len(), 1, "on page 1, shrunk: {im:?}");
        assert!(im[0][0].1 < COLUMN_W * 1030.0 / 1400.0 && im[0][0].1 > 0.0);
    }

    /// The check the report tests apply: the old layout (a figure, then a forced page break before the next
    /// section) is flagged; the same content packed is not.
    #[test]
    fn a_figure_over_a_blank_half_page_is_flagged() {
        let mut old = Layout::new("f");
        old.figure("a", &img(800), 560.0, "a figure closing its section");
        old.page_break();
        old.heading("Next section", 60.0);
        old.paragraph(&"text ".repeat(300));
        let pages = old.pages_used();
        assert_eq!(figure_over_blank_half(&pages), [1], "{pages:?}");
        let mut new = Layout::new("f");
        new.figure("a", &img(800), 560.0, "a figure closing its section");
        new.heading("Next section", 60.0);
        new.paragraph(&"text ".repeat(300));
        assert!(figure_over_blank_half(&new.pages_used()).is_empty());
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
