//! `calflow stage NAME`: the body of one built-in stage process.

use crate::runtime::stage::StageContext;

#[derive(clap::Args, Debug)]
pub struct StageArgs {
    /// The stage's name (for `ps`; the launcher passes the full spec in the environment).
    pub name: String,
}

pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    let mut ctx = StageContext::from_env()?;
    let span = tracing::info_span!("stage", name = %args.name);
    let _enter = span.enter();
    let kind = crate::stages::kind(&ctx.spec().kind)
        .ok_or_else(|| anyhow::anyhow!("unknown stage kind `{}`", ctx.spec().kind))?;
    let body = kind
        .run
        .ok_or_else(|| anyhow::anyhow!("stage kind `{}` runs its own executable", kind.kind))?;
    body(&mut ctx)
}
