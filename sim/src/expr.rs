//! The arithmetic of scenario files: numbers, named values, `+ − * /`, parentheses and a few
//! functions, some of which draw random numbers (`U`, `I`, `choose`).
//!
//! Expressions are parsed once, at load time, against a [`Names`] table, so evaluation only
//! indexes a fixed register array and never allocates.

use std::f32::consts::PI;

use rand::{Rng, RngExt};

/// Registers available to one scenario's expressions.
pub const MAX_REGISTERS: usize = 96;

#[derive(Clone, Debug, PartialEq)]
pub enum Expr {
    Num(f32),
    Reg(usize),
    Neg(Box<Expr>),
    Bin(Op, Box<Expr>, Box<Expr>),
    Call(Func, Vec<Expr>),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Add,
    Sub,
    Mul,
    Div,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Func {
    /// Uniform real in [a, b).
    Uniform,
    /// Uniform integer in [a, b], both ends included.
    Integer,
    /// One of the arguments, uniformly.
    Choose,
    /// `pick(i, v0, v1, …)`: the argument at index `i` (rounded, wrapped).
    Pick,
    Sin,
    Cos,
    Atan2,
    Abs,
    Sqrt,
    Min,
    Max,
    Mod,
    Floor,
}

impl Func {
    fn by_name(name: &str) -> Option<(Func, usize, usize)> {
        // (function, minimum arity, maximum arity)
        Some(match name {
            "U" => (Func::Uniform, 2, 2),
            "I" => (Func::Integer, 2, 2),
            "choose" => (Func::Choose, 1, 64),
            "pick" => (Func::Pick, 2, 64),
            "sin" => (Func::Sin, 1, 1),
            "cos" => (Func::Cos, 1, 1),
            "atan2" => (Func::Atan2, 2, 2),
            "abs" => (Func::Abs, 1, 1),
            "sqrt" => (Func::Sqrt, 1, 1),
            "min" => (Func::Min, 2, 64),
            "max" => (Func::Max, 2, 64),
            "mod" => (Func::Mod, 2, 2),
            "floor" => (Func::Floor, 1, 1),
            _ => return None,
        })
    }
    /// True when the function draws random numbers.
    fn is_random(self) -> bool {
        matches!(self, Func::Uniform | Func::Integer | Func::Choose)
    }
}

/// Name → register table of one scenario.
#[derive(Clone, Debug, Default)]
pub struct Names {
    names: Vec<String>,
}

impl Names {
    pub fn get(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
    /// The register of `name`, creating it if new.
    pub fn define(&mut self, name: &str) -> Result<usize, String> {
        if let Some(i) = self.get(name) {
            return Ok(i);
        }
        if self.names.len() >= MAX_REGISTERS {
            return Err(format!("too many named values (at most {MAX_REGISTERS})"));
        }
        self.names.push(name.to_string());
        Ok(self.names.len() - 1)
    }
}

pub fn is_identifier(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

impl Expr {
    /// Parses `text`; every name must already be in `names` (or be `pi`).
    pub fn parse(text: &str, names: &Names) -> Result<Expr, String> {
        // Parsing, evaluating and dropping recurse over the tree: its size and nesting are
        // bounded so that no file can exhaust the stack.
        if text.len() > MAX_EXPR_LEN {
            return Err(format!(
                "an expression of {} bytes is longer than the limit of {MAX_EXPR_LEN}",
                text.len()
            ));
        }
        let mut p = Parser { s: text.as_bytes(), pos: 0, names, depth: 0 };
        let e = p.expr()?;
        p.skip_ws();
        if p.pos != p.s.len() {
            return Err(format!("unexpected {:?} at column {} of {text:?}", p.s[p.pos] as char, p.pos + 1));
        }
        Ok(e)
    }

    /// Whether evaluating draws random numbers.
    pub fn is_random(&self) -> bool {
        match self {
            Expr::Num(_) | Expr::Reg(_) => false,
            Expr::Neg(e) => e.is_random(),
            Expr::Bin(_, a, b) => a.is_random() || b.is_random(),
            Expr::Call(f, args) => f.is_random() || args.iter().any(Expr::is_random),
        }
    }

    pub fn eval(&self, regs: &[f32; MAX_REGISTERS], rng: &mut dyn Rng) -> f32 {
        match self {
            Expr::Num(v) => *v,
            Expr::Reg(i) => regs[*i],
            Expr::Neg(e) => -e.eval(regs, rng),
            Expr::Bin(op, a, b) => {
                let (a, b) = (a.eval(regs, rng), b.eval(regs, rng));
                match op {
                    Op::Add => a + b,
                    Op::Sub => a - b,
                    Op::Mul => a * b,
                    Op::Div => a / b,
                }
            }
            Expr::Call(f, args) => {
                let arg = |k: usize, rng: &mut dyn Rng| args[k].eval(regs, rng);
                match f {
                    Func::Uniform => {
                        let (a, b) = (arg(0, rng), arg(1, rng));
                        a + (b - a) * rng.random::<f32>()
                    }
                    Func::Integer => {
                        let (a, b) = (arg(0, rng).round() as i64, arg(1, rng).round() as i64);
                        if b <= a { a as f32 } else { rng.random_range(a..=b) as f32 }
                    }
                    Func::Choose => {
                        let k = rng.random_range(0..args.len());
                        arg(k, rng)
                    }
                    Func::Pick => {
                        let n = args.len() - 1;
                        let i = (arg(0, rng).round() as i64).rem_euclid(n as i64) as usize;
                        arg(1 + i, rng)
                    }
                    Func::Sin => arg(0, rng).sin(),
                    Func::Cos => arg(0, rng).cos(),
                    Func::Atan2 => arg(0, rng).atan2(arg(1, rng)),
                    Func::Abs => arg(0, rng).abs(),
                    Func::Sqrt => arg(0, rng).sqrt(),
                    Func::Min => (0..args.len()).map(|k| arg(k, rng)).fold(f32::INFINITY, f32::min),
                    Func::Max => (0..args.len()).map(|k| arg(k, rng)).fold(f32::NEG_INFINITY, f32::max),
                    Func::Mod => arg(0, rng).rem_euclid(arg(1, rng)),
                    Func::Floor => arg(0, rng).floor(),
                }
            }
        }
    }
}

/// The longest expression text a scenario file may hold, in bytes.
pub const MAX_EXPR_LEN: usize = 4096;
/// The deepest nesting of parentheses, calls and unary minus.
pub const MAX_NESTING: usize = 64;

struct Parser<'a> {
    s: &'a [u8],
    pos: usize,
    names: &'a Names,
    /// Parentheses, calls and unary minus open around the current position.
    depth: usize,
}

impl Parser<'_> {
    /// Runs `f` one nesting level deeper, refusing past [`MAX_NESTING`].
    fn nested<T>(&mut self, f: impl FnOnce(&mut Self) -> Result<T, String>) -> Result<T, String> {
        if self.depth >= MAX_NESTING {
            return Err(format!(
                "the expression is nested deeper than {MAX_NESTING} levels (column {})",
                self.pos + 1
            ));
        }
        self.depth += 1;
        let out = f(self);
        self.depth -= 1;
        out
    }

    fn skip_ws(&mut self) {
        while self.pos < self.s.len() && self.s[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.s.get(self.pos).copied()
    }
    fn text(&self) -> String {
        String::from_utf8_lossy(self.s).into_owned()
    }
    fn expr(&mut self) -> Result<Expr, String> {
        let mut e = self.term()?;
        while let Some(c @ (b'+' | b'-')) = self.peek() {
            self.pos += 1;
            let r = self.term()?;
            e = Expr::Bin(if c == b'+' { Op::Add } else { Op::Sub }, Box::new(e), Box::new(r));
        }
        Ok(e)
    }
    fn term(&mut self) -> Result<Expr, String> {
        let mut e = self.unary()?;
        while let Some(c @ (b'*' | b'/')) = self.peek() {
            self.pos += 1;
            let r = self.unary()?;
            e = Expr::Bin(if c == b'*' { Op::Mul } else { Op::Div }, Box::new(e), Box::new(r));
        }
        Ok(e)
    }
    fn unary(&mut self) -> Result<Expr, String> {
        if self.peek() == Some(b'-') {
            self.pos += 1;
            return self.nested(|p| Ok(Expr::Neg(Box::new(p.unary()?))));
        }
        self.primary()
    }
    fn primary(&mut self) -> Result<Expr, String> {
        match self.peek() {
            Some(b'(') => {
                self.pos += 1;
                let e = self.nested(Self::expr)?;
                if self.peek() != Some(b')') {
                    return Err(format!("missing ')' in {:?}", self.text()));
                }
                self.pos += 1;
                Ok(e)
            }
            Some(c) if c.is_ascii_digit() || c == b'.' => {
                let start = self.pos;
                while self.pos < self.s.len()
                    && (self.s[self.pos].is_ascii_digit()
                        || matches!(self.s[self.pos], b'.' | b'e' | b'E')
                        || (matches!(self.s[self.pos], b'+' | b'-')
                            && matches!(self.s[self.pos - 1], b'e' | b'E')))
                {
                    self.pos += 1;
                }
                let t = std::str::from_utf8(&self.s[start..self.pos]).unwrap_or("");
                t.parse::<f32>().map(Expr::Num).map_err(|_| format!("bad number {t:?} in {:?}", self.text()))
            }
            Some(c) if c.is_ascii_alphabetic() || c == b'_' => {
                let start = self.pos;
                while self.pos < self.s.len()
                    && (self.s[self.pos].is_ascii_alphanumeric() || self.s[self.pos] == b'_')
                {
                    self.pos += 1;
                }
                let name = std::str::from_utf8(&self.s[start..self.pos]).unwrap_or("");
                if self.peek() == Some(b'(') {
                    self.pos += 1;
                    let (f, lo, hi) = Func::by_name(name)
                        .ok_or_else(|| format!("unknown function {name:?} in {:?}", self.text()))?;
                    let mut args = Vec::new();
                    if self.peek() != Some(b')') {
                        loop {
                            args.push(self.nested(Self::expr)?);
                            match self.peek() {
                                Some(b',') => self.pos += 1,
                                Some(b')') => break,
                                _ => return Err(format!("expected ',' or ')' in {:?}", self.text())),
                            }
                        }
                    }
                    self.pos += 1;
                    if args.len() < lo || args.len() > hi {
                        return Err(format!(
                            "{name}() takes {lo}..={hi} arguments, got {} in {:?}",
                            args.len(),
                            self.text()
                        ));
                    }
                    Ok(Expr::Call(f, args))
                } else if name == "pi" {
                    Ok(Expr::Num(PI))
                } else {
                    self.names
                        .get(name)
                        .map(Expr::Reg)
                        .ok_or_else(|| format!("unknown name {name:?} in {:?}", self.text()))
                }
            }
            Some(c) => Err(format!("unexpected {:?} in {:?}", c as char, self.text())),
            None => Err(format!("unexpected end of {:?}", self.text())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn eval(text: &str, names: &Names, regs: &[f32; MAX_REGISTERS]) -> f32 {
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        Expr::parse(text, names).unwrap().eval(regs, &mut rng)
    }

    #[test]
    fn arithmetic_precedence_and_functions() {
        let mut names = Names::default();
        let gx = names.define("gx").unwrap();
        let mut regs = [0.0; MAX_REGISTERS];
        regs[gx] = 5.0;
        assert_eq!(eval("(gx - 1.4) / 2", &names, &regs), 1.8);
        assert_eq!(eval("1 + 2 * 3 - -4", &names, &regs), 11.0);
        assert_eq!(eval("pick(2, 10, 20, 30)", &names, &regs), 30.0);
        assert_eq!(eval("pick(5, 10, 20, 30)", &names, &regs), 30.0, "indices wrap");
        assert_eq!(eval("mod(-1, 4) + max(1, gx, 3) + abs(-2)", &names, &regs), 10.0);
        assert!((eval("cos(pi) + sin(pi / 2)", &names, &regs)).abs() < 1e-6);
        assert_eq!(eval("1.5e1", &names, &regs), 15.0);
    }

    #[test]
    fn random_functions_stay_in_range() {
        let names = Names::default();
        let regs = [0.0; MAX_REGISTERS];
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let u = Expr::parse("U(2.5, 9.5)", &names).unwrap();
        let i = Expr::parse("I(1, 3)", &names).unwrap();
        let c = Expr::parse("choose(-1, 1)", &names).unwrap();
        assert!(u.is_random() && !Expr::parse("1 + 2", &names).unwrap().is_random());
        let mut seen = [false; 3];
        for _ in 0..500 {
            assert!((2.5..9.5).contains(&u.eval(&regs, &mut rng)));
            let k = i.eval(&regs, &mut rng);
            seen[k as usize - 1] = true;
            assert!(c.eval(&regs, &mut rng).abs() == 1.0);
        }
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn errors_name_the_problem() {
        let names = Names::default();
        assert!(Expr::parse("gx + 1", &names).unwrap_err().contains("unknown name \"gx\""));
        assert!(Expr::parse("foo(1)", &names).unwrap_err().contains("unknown function"));
        assert!(Expr::parse("U(1)", &names).unwrap_err().contains("takes 2..=2"));
        assert!(Expr::parse("(1 + 2", &names).unwrap_err().contains("missing ')'"));
        assert!(Expr::parse("1 + ", &names).unwrap_err().contains("unexpected end"));
        assert!(Expr::parse("1 2", &names).unwrap_err().contains("column 3"));
    }

    /// Hostile depth is refused with an error instead of overflowing the stack (a scenario
    /// file with 100 000 nested parentheses aborted the process with exit 134).
    #[test]
    fn nesting_and_length_are_bounded() {
        let names = Names::default();
        let deep = |open: &str, close: &str, n: usize| format!("{}1{}", open.repeat(n), close.repeat(n));
        assert_eq!(eval(&deep("(", ")", MAX_NESTING), &names, &[0.0; MAX_REGISTERS]), 1.0);
        for text in [deep("(", ")", MAX_NESTING + 1), deep("-", "", 1000), deep("max(", ", 2)", 500)] {
            let e = Expr::parse(&text, &names).unwrap_err();
            assert!(e.contains("nested deeper than 64 levels"), "{e}");
        }
        let e = Expr::parse(&deep("(", ")", 100_000), &names).unwrap_err();
        assert!(e.contains("longer than the limit of 4096"), "{e}");
        // A long flat chain within the limit parses and evaluates.
        let chain = vec!["1"; 2000].join("+");
        assert_eq!(eval(&chain, &names, &[0.0; MAX_REGISTERS]), 2000.0);
    }
}
