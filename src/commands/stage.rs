//! `calflow stage NAME`: the body of one built-in stage process.

use crate::runtime::stage;

#[derive(clap::Args, Debug)]
pub struct StageArgs {
    /// The stage's name (for `ps`; the launcher passes the full spec in the environment).
    pub name: String,
}

/// Runs the stage and exits with the code that tells the launcher how it ended.
pub fn run(args: &StageArgs) -> ! {
    let span = tracing::info_span!("stage", name = %args.name);
    let _enter = span.enter();
    let code = stage::exit_code(|ctx| {
        if ctx.spec().kind == crate::pipeline::BRIDGE {
            return crate::runtime::bridge::run(ctx);
        }
        let kind = crate::stages::kind(&ctx.spec().kind)
            .ok_or_else(|| anyhow::anyhow!("unknown stage kind `{}`", ctx.spec().kind))?;
        let body = kind
            .run
            .ok_or_else(|| anyhow::anyhow!("stage kind `{}` runs its own executable", kind.kind))?;
        body(ctx)
    });
    drop(_enter);
    std::process::exit(code)
}
