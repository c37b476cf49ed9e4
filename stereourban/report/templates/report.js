function sortBy(th){const t=th.closest('table'),i=[...th.parentNode.children].indexOf(th);
 const groups=[];let g=null;for(const r of t.tBodies[0].rows){if(r.classList.contains('video')){g=[r];groups.push(g)}else if(g){g.push(r)}}
 const dir=th.dataset.dir==='asc'?-1:1;th.dataset.dir=dir>0?'asc':'desc';
 const val=r=>{const c=r.children[i];const v=c?c.dataset.v??c.textContent:'';const n=parseFloat(v);return isNaN(n)?v:n};
 groups.sort((a,b)=>{const x=val(a[0]),y=val(b[0]);return (x>y?1:x<y?-1:0)*dir});
 for(const grp of groups)for(const r of grp)t.tBodies[0].appendChild(r)}
function applyFilter(){const st=document.getElementById('status').value,sc=document.getElementById('scenario').value;
 for(const r of document.querySelectorAll('#items tbody tr')){const s=(r.dataset.status||'').split(' '),c=(r.dataset.scenarios||'').split(' ');
  r.style.display=((!st||s.includes(st))&&(!sc||c.includes(sc)))?'':'none'}}
document.addEventListener('DOMContentLoaded',()=>{for(const th of document.querySelectorAll('th'))th.addEventListener('click',()=>sortBy(th));
 for(const id of ['status','scenario']){const e=document.getElementById(id);if(e)e.addEventListener('change',applyFilter)}});
