//! Counts of a `PlanRequest`'s repeated fields, read off the wire before prost decodes it.
//!
//! prost builds every element of a repeated field before any validation runs, and an empty
//! element costs 2 bytes on the wire but a whole struct in memory: 4 MiB of empty `EgoState`s
//! decode to about 117 MB, 4 MiB of empty `Agent`s to about 120 MB. So the codec scans the
//! message first (tags and lengths only, nothing allocated) and refuses one whose counts exceed
//! the limits below with INVALID_ARGUMENT naming the field, before prost allocates. A message
//! the scan cannot parse is left to prost, whose decode error names the bad field.
use crate::raster::{MAX_AGENTS, MAX_FRAME_POINTS, MAX_LANES, MAX_LINE_POINTS};

/// Most `ego_history`, `bev_history` or `observations` entries in one message (a model's H is
/// 12 today; validation then asks for exactly H).
pub const MAX_FRAMES: usize = 256;

/// Field numbers (proto/dap/v1/planner.proto).
mod field {
    pub const EGO_HISTORY: u32 = 3;
    pub const BEV_HISTORY: u32 = 4;
    pub const OBSERVATIONS: u32 = 10;
    pub const AGENTS: u32 = 1;
    pub const LANES: u32 = 2;
    pub const CENTERLINE: u32 = 1;
    pub const LEFT_LINE: u32 = 5;
    pub const RIGHT_LINE: u32 = 6;
}

const LEN: u8 = 2;

/// One field of a message: its number, wire type, and for length-delimited ones the payload.
struct Field<'a> {
    number: u32,
    wire: u8,
    payload: &'a [u8],
}

fn varint(b: &mut &[u8]) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let (&byte, rest) = b.split_first()?;
        *b = rest;
        v |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

/// The fields of `b`, in order; None at the first byte that does not parse.
fn fields(mut b: &[u8]) -> impl Iterator<Item = Option<Field<'_>>> {
    std::iter::from_fn(move || {
        if b.is_empty() {
            return None;
        }
        let parsed = (|| {
            let tag = varint(&mut b)?;
            let (number, wire) = (u32::try_from(tag >> 3).ok()?, (tag & 7) as u8);
            let payload: &[u8] = match wire {
                0 => {
                    varint(&mut b)?;
                    &[]
                }
                1 | 5 => {
                    let n = if wire == 1 { 8 } else { 4 };
                    b = b.get(n..)?;
                    &[]
                }
                LEN => {
                    let n = usize::try_from(varint(&mut b)?).ok()?;
                    let (p, rest) = (b.get(..n)?, b.get(n..)?);
                    b = rest;
                    p
                }
                _ => return None,
            };
            Some(Field { number, wire, payload })
        })();
        if parsed.is_none() {
            b = &[];
        }
        Some(parsed)
    })
}

/// How many length-delimited fields numbered `number` `b` holds, and their payloads through `each`;
/// None when `b` does not parse.
fn count(b: &[u8], number: u32, mut each: impl FnMut(&[u8]) -> Result<(), String>) -> Option<Result<usize, String>> {
    let mut n = 0;
    for f in fields(b) {
        let f = f?;
        if f.number == number && f.wire == LEN {
            n += 1;
            if let Err(e) = each(f.payload) {
                return Some(Err(e));
            }
        }
    }
    Some(Ok(n))
}

fn at_most(path: &str, n: usize, max: usize, what: &str) -> Result<(), String> {
    if n > max {
        Err(format!("{path}: expected at most {max} {what}, got {n}"))
    } else {
        Ok(())
    }
}

/// Err("field: why") when the encoded `PlanRequest` in `b` has more entries than the limits
/// allow; Ok when it is within them or does not parse (prost reports that).
pub fn check_plan_request(b: &[u8]) -> Result<(), String> {
    let top = |number, name: &str| -> Result<(), String> {
        let mut k = 0usize;
        let n = count(b, number, |obs| {
            let r =
                if number == field::OBSERVATIONS { check_observation(&format!("{name}[{k}]"), obs) } else { Ok(()) };
            k += 1;
            r
        });
        match n {
            Some(Ok(n)) => at_most(name, n, MAX_FRAMES, "entries"),
            Some(Err(e)) => Err(e),
            None => Ok(()),
        }
    };
    top(field::EGO_HISTORY, "ego_history")?;
    top(field::BEV_HISTORY, "bev_history")?;
    top(field::OBSERVATIONS, "observations")
}

/// The counts of one `SceneObservation` (the same limits and messages as `raster::check_counts`,
/// whose checks run again on the decoded message).
fn check_observation(path: &str, b: &[u8]) -> Result<(), String> {
    if let Some(n) = count(b, field::AGENTS, |_| Ok(())) {
        at_most(&format!("{path}.agents"), n?, MAX_AGENTS, "agents per frame")?;
    }
    let mut points = 0usize;
    let mut lane = 0usize;
    let lanes = count(b, field::LANES, |l| {
        for (number, name) in
            [(field::CENTERLINE, "centerline"), (field::LEFT_LINE, "left_line"), (field::RIGHT_LINE, "right_line")]
        {
            if let Some(Ok(n)) = count(l, number, |_| Ok(())) {
                at_most(&format!("{path}.lanes[{lane}].{name}"), n, MAX_LINE_POINTS, "points")?;
                points += n;
            }
        }
        lane += 1;
        Ok(())
    });
    if let Some(n) = lanes {
        at_most(&format!("{path}.lanes"), n?, MAX_LANES, "lanes per frame")?;
    }
    at_most(&format!("{path}.lanes"), points, MAX_FRAME_POINTS, "points per frame (all polylines together)")
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;
    use crate::proto::{Agent, EgoState, Lane, PlanRequest, Point2, SceneObservation};

    fn check(req: &PlanRequest) -> Result<(), String> {
        check_plan_request(&req.encode_to_vec())
    }

    #[test]
    fn counts_past_the_limits_are_refused_naming_the_field() {
        let ok = PlanRequest { ego_history: vec![EgoState::default(); 12], ..Default::default() };
        assert_eq!(check(&ok), Ok(()));
        let many = PlanRequest { ego_history: vec![EgoState::default(); MAX_FRAMES + 1], ..Default::default() };
        assert_eq!(check(&many), Err(format!("ego_history: expected at most {MAX_FRAMES} entries, got 257")));

        let obs = |agents: usize, lanes: usize, pts: usize| SceneObservation {
            agents: vec![Agent::default(); agents],
            lanes: vec![Lane { centerline: vec![Point2::default(); pts], ..Default::default() }; lanes],
        };
        let req = |o: Vec<SceneObservation>| PlanRequest { observations: o, ..Default::default() };
        assert_eq!(check(&req(vec![obs(MAX_AGENTS, 4, 100)])), Ok(()));
        assert_eq!(
            check(&req(vec![obs(1, 1, 2), obs(MAX_AGENTS + 1, 1, 2)])),
            Err(format!("observations[1].agents: expected at most {MAX_AGENTS} agents per frame, got 513"))
        );
        assert_eq!(
            check(&req(vec![obs(1, MAX_LANES + 1, 2)])),
            Err(format!("observations[0].lanes: expected at most {MAX_LANES} lanes per frame, got 513"))
        );
        assert_eq!(
            check(&req(vec![obs(1, 2, MAX_LINE_POINTS + 1)])),
            Err(format!("observations[0].lanes[0].centerline: expected at most {MAX_LINE_POINTS} points, got 4097"))
        );
        assert!(check(&req(vec![obs(1, 17, MAX_LINE_POINTS)]))
            .is_err_and(|e| e.starts_with("observations[0].lanes: expected at most 65536 points per frame")));
    }

    #[test]
    fn bytes_that_do_not_parse_are_left_to_prost() {
        for b in [&[0xff_u8][..], &[0x1a, 0x05, 0x00], &[0x0f], &[]] {
            assert_eq!(check_plan_request(b), Ok(()), "{b:?}");
        }
    }
}
